"""Log a patrol to an MCAP file that Foxglove plays back and the rerun viewer opens.

Channels (log_time = simulated time in ns from the patrol's start):
| topic | encoding | schema | rate |
|---|---|---|---|
| /scene/buildings | protobuf | foxglove.SceneUpdate | once (buildings, ground) |
| /scene/robots | protobuf | foxglove.SceneUpdate | every PoseFrame |
| /robots/points | protobuf | foxglove.PointCloud | every PoseFrame (robots, coloured; what rerun shows in 3D) |
| /links/points | protobuf | foxglove.PointCloud | every PlanFrame (links as dotted lines coloured by rate, for rerun) |
| /scene/links | protobuf | foxglove.SceneUpdate | every PlanFrame (links, targets) |
| /team/metrics | protobuf | relaynet.TeamMetrics | every PlanFrame (λ2, relays, planner ms: Foxglove's Plot panel) |
| /plots/lambda2 | cdr | std_msgs/msg/Float64MultiArray | every PoseFrame: data = [λ2] (rerun plots it) |
| /team/state | json | jsonschema | every PlanFrame (positions, λ2, power) |
| /team/poses | json | jsonschema | every PoseFrame, i.e. every control step (positions, λ2, feasible, power) |
| /planner/input_image, /planner/output_image | protobuf | foxglove.RawImage | when present |
| /planner/grid | protobuf | foxglove.Grid | with the images: both on the map, fields planner (max), input, output |
| /events | protobuf | foxglove.Log | events |

Why: Foxglove protobuf schemas because both Foxglove and the rerun viewer understand them
(rerun ignores JSON channels). rerun plots no Foxglove schema, so λ2 is also on a
generic ROS 2 `Float64MultiArray` channel, which its importer turns into `Scalars`
(`sim.recorders.ros2_msgs`). The planner's images are also a `foxglove.Grid` in
frame `planner` (its image centre, placed under `world` on `/tf` at each tick), so a
3D panel draws what the ConvAE saw and drew at its true place and scale on the map. rerun 0.41 turns PointCloud, RawImage and Log into its own
archetypes but shows SceneUpdate only as decoded fields, hence the robots' point cloud.
`/team/state` stays JSON so a script can read the team's state with nothing but `mcap`
and `json`. One low-level `mcap.writer.Writer` carries both encodings; protobuf schemas are registered from each message's FileDescriptorSet
(`mcap_protobuf.schema.register_schema`).

Crash bound: chunks are at most `chunk_bytes` (256 KiB) and the writer closes its chunk and
flushes the file every `flush_sim_s` of simulated time or `flush_wall_s` of wall time. After
a SIGKILL every message in a completed chunk is recoverable by a stream reader
(`readback.read_team_state` does it); the file has no summary then, so indexed readers
reject it. Every other exit path (close, `with`, atexit, Ctrl-C, SIGTERM) writes the summary.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.timestamp_pb2 import Timestamp  # also registers google/protobuf/timestamp.proto
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from sim.frames import Buildings, PlanFrame, PoseFrame
from sim.recorders.base import FileRecorder
from sim.recorders import palette as pal
from sim.recorders import ros2_msgs

T_BUILDINGS = "/scene/buildings"
T_ROBOTS = "/scene/robots"
T_ROBOT_POINTS = "/robots/points"
T_LINK_POINTS = "/links/points"
LINK_DOT_M = 2.0  # m between the dots that draw a link in /links/points
# rerun's viewer roots its 3D view in the frame it names `tf#/`: an identity transform from it to
# `world` puts everything on the map there (Foxglove shows it as one more root frame)
RERUN_ROOT = "tf#/"
T_LINKS = "/scene/links"
T_METRICS = "/team/metrics"
T_PLOT_LAMBDA2 = "/plots/lambda2"
T_STATE = "/team/state"
T_POSES = "/team/poses"
T_IMG_IN = "/planner/input_image"
T_IMG_OUT = "/planner/output_image"
T_GRID = "/planner/grid"
T_EVENTS = "/events"
T_TF = "/tf"  # foxglove.FrameTransforms: world -> task_<i> / relay_<j> at every pose sample
FRAME = "world"
PLANNER_FRAME = "planner"  # the planner images' centre; its pose under `world` changes every tick
GRID_Z = 0.05  # m: just above the street plate

_XY_LIST = {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}
_TEAM_FIELDS: dict[str, Any] = {
    "t": {"type": "number", "description": "simulated time, s"},
    "task_xy": _XY_LIST,
    "relay_xy": _XY_LIST,
    "relay_active": {"type": "array", "items": {"type": "boolean"}},
    "lambda2": {"type": "number"},
    "connected": {"type": "boolean"},
    "power_dbm": {"type": "number"},
}

TEAM_STATE_SCHEMA: dict[str, Any] = {
    "title": "relaynet.TeamState",
    "description": "Team state at one planning tick; positions in metres, world frame (x east, y north).",
    "type": "object",
    "properties": {**_TEAM_FIELDS, "tick": {"type": "integer"}, "relays_in_use": {"type": "integer"}},
    "required": ["t", "task_xy", "relay_xy", "lambda2", "connected", "power_dbm"],
}

TEAM_POSES_SCHEMA: dict[str, Any] = {
    "title": "relaynet.TeamPoses",
    "description": "Team state at one control step (10 Hz); positions in metres, world frame. λ2 is over the task "
                   "robots and the active relays; feasible is false when the team is broken and the working relays, "
                   "spread over the task team's minimum spanning tree, would not connect it either (λ2 <= 5e-4).",
    "type": "object",
    "properties": {**_TEAM_FIELDS, "feasible": {"type": "boolean"}},
    "required": ["t", "task_xy", "relay_xy", "relay_active", "lambda2", "connected", "power_dbm"],
}


def _team_metrics_class() -> type:
    """A small protobuf message with numeric fields, for Foxglove's Plot panel and rerun.

    Built at import from a descriptor (no generated code to keep in sync); registered in
    the default pool next to google.protobuf.Timestamp, which it uses for its stamp.
    """
    name = "relaynet/TeamMetrics.proto"
    pool = descriptor_pool.Default()
    try:
        desc = pool.FindMessageTypeByName("relaynet.TeamMetrics")
    except KeyError:
        f = descriptor_pb2.FileDescriptorProto(name=name, package="relaynet", syntax="proto3")
        f.dependency.append("google/protobuf/timestamp.proto")
        m = f.message_type.add(name="TeamMetrics")
        fd = descriptor_pb2.FieldDescriptorProto
        fields = [
            ("timestamp", fd.TYPE_MESSAGE, ".google.protobuf.Timestamp"),
            ("t", fd.TYPE_DOUBLE, None),
            ("tick", fd.TYPE_INT64, None),
            ("lambda2", fd.TYPE_DOUBLE, None),
            ("lambda2_threshold", fd.TYPE_DOUBLE, None),
            ("connected", fd.TYPE_BOOL, None),
            ("relays_in_use", fd.TYPE_INT32, None),
            ("relays_needed", fd.TYPE_INT32, None),
            ("planner_ms", fd.TYPE_DOUBLE, None),
            ("power_dbm", fd.TYPE_DOUBLE, None),
        ]
        for number, (fname, ftype, tname) in enumerate(fields, start=1):
            field = m.field.add(name=fname, number=number, type=ftype, label=fd.LABEL_OPTIONAL)
            if tname:
                field.type_name = tname
        pool.Add(f)
        desc = pool.FindMessageTypeByName("relaynet.TeamMetrics")
    return message_factory.GetMessageClass(desc)


TeamMetrics = _team_metrics_class()


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _set_color(c: Color, rgba: tuple[int, ...] | np.ndarray) -> None:
    c.r, c.g, c.b, c.a = (float(v) / 255.0 for v in rgba)


_LINE_POINTS = LinePrimitive.DESCRIPTOR.fields_by_name["points"].number
_LINE_COLORS = LinePrimitive.DESCRIPTOR.fields_by_name["colors"].number
assert [f.number for f in Point3.DESCRIPTOR.fields] == [1, 2, 3]  # x, y, z: what the packing assumes
assert [f.number for f in Color.DESCRIPTOR.fields] == [1, 2, 3, 4]  # r, g, b, a


def _repeated_doubles(field_number: int, values: np.ndarray) -> bytes:
    """Wire bytes of a repeated sub-message field whose message is K doubles numbered 1..K.

    Why: adding Point3/Color elements one by one costs ~1.5 µs each; this packs all of
    them with numpy (every double written explicitly, which protobuf accepts) and the caller
    merges them with one C-level `MergeFromString`. values: (P, K) float64, K <= 14.
    """
    p, k = values.shape
    fields = [("key", "u1"), ("len", "u1")]
    for i in range(k):
        fields += [(f"k{i}", "u1"), (f"v{i}", "<f8")]
    rec = np.empty(p, dtype=np.dtype(fields))  # packed: 2 + 9K bytes per element
    rec["key"] = (field_number << 3) | 2  # length-delimited
    rec["len"] = 9 * k
    for i in range(k):
        rec[f"k{i}"] = ((i + 1) << 3) | 1  # 64-bit
        rec[f"v{i}"] = values[:, i]
    return rec.tobytes()


class _RobotsTemplate:
    """The robots' SceneUpdate serialized once; each frame patches its pose bytes in place.

    Why: protobuf has no batch setters, and filling ~30 primitives per frame attribute by
    attribute costs more than the rest of the frame. Every varying number here is a double,
    which protobuf stores as a tag plus 8 fixed bytes, so the template is built with unique
    non-zero sentinels (proto3 would omit zeros), their byte offsets are found once, and a
    frame is one vectorized write of (R, 10) doubles. Writing an explicit 0.0 later is still
    valid protobuf. The template is rebuilt when a relay's colour (active flag) changes.
    Entity timestamps are left out (a varint of varying length); Foxglove then uses the
    message's log time, which is the simulated time.
    """

    N_SLOTS = 10  # per robot: cube x, y, qz, qw; arrow x, y, qz, qw; label x, y

    def __init__(self, n_task: int, n_relay: int, marker: float, relay_active: np.ndarray) -> None:
        self.n_task, self.n_relay, self.marker = n_task, n_relay, marker
        self.active = np.asarray(relay_active, dtype=bool).copy()
        n = n_task + n_relay
        # Sentinels: distinct, non-zero, and not a plausible coordinate.
        sentinels = -1.0e300 * (1.0 + np.arange(n * self.N_SLOTS, dtype=np.float64) / 1e6)  # (R*10,)
        msg = self._build(sentinels.reshape(n, self.N_SLOTS))
        raw = msg.SerializeToString()
        offsets = [raw.find(v.tobytes()) for v in sentinels]
        if min(offsets) < 0 or any(raw.count(v.tobytes()) != 1 for v in sentinels):
            raise RuntimeError("robot SceneUpdate template: a pose slot was not found exactly once")
        self.buf = np.frombuffer(bytearray(raw), dtype=np.uint8).copy()  # (bytes,)
        self.index = np.asarray(offsets, dtype=np.int64)[:, None] + np.arange(8)  # (R*10, 8)

    def _build(self, slots: np.ndarray) -> SceneUpdate:
        """The message with `slots` (R, 10) in the varying fields; constants filled normally."""
        m, z = self.marker, pal.Z_ROBOT
        msg = SceneUpdate()
        task = msg.entities.add(id="task_robots", frame_id=FRAME)
        relay = msg.entities.add(id="relay_robots", frame_id=FRAME)
        colors = [pal.TASK_RGBA] * self.n_task + [tuple(c) for c in pal.relay_rgba(self.active)]
        labels = [f"T{i}" for i in range(self.n_task)] + [f"R{j}" for j in range(self.n_relay)]
        for r, s in enumerate(slots.tolist()):
            e = task if r < self.n_task else relay
            c = e.cubes.add()
            c.pose.position.x, c.pose.position.y, c.pose.position.z = s[0], s[1], z
            c.pose.orientation.z, c.pose.orientation.w = s[2], s[3]
            c.size.x, c.size.y, c.size.z = 1.6 * m, 1.0 * m, 0.8 * m
            _set_color(c.color, colors[r])
            a = e.arrows.add(shaft_length=1.5 * m, shaft_diameter=0.25 * m, head_length=0.6 * m, head_diameter=0.6 * m)
            a.pose.position.x, a.pose.position.y, a.pose.position.z = s[4], s[5], z + 0.5 * m
            a.pose.orientation.z, a.pose.orientation.w = s[6], s[7]
            _set_color(a.color, pal.HEADING_RGBA)
            tx = e.texts.add(text=labels[r], billboard=True, font_size=14.0, scale_invariant=True)
            tx.pose.position.x, tx.pose.position.y, tx.pose.position.z = s[8], s[9], z + 1.5 * m
            tx.pose.orientation.w = 1.0
            _set_color(tx.color, (255, 255, 255, 255))
        return msg

    def fits(self, f: PoseFrame) -> bool:
        """Same team sizes and relay colours as the template."""
        return (
            len(f.task_xy) == self.n_task
            and len(f.relay_xy) == self.n_relay
            and np.array_equal(np.asarray(f.relay_active, dtype=bool), self.active)
        )

    def fill(self, xy: np.ndarray, q: np.ndarray) -> bytes:
        """Serialized SceneUpdate for robots at `xy` `(R, 2)` facing `q` `(R, 4)` (xyzw): one
        vectorized write of all pose doubles."""
        slots = np.column_stack([xy, q[:, 2:], xy, q[:, 2:], xy])  # (R, 10)
        self.buf[self.index] = slots.astype("<f8").reshape(-1, 1).view(np.uint8)  # (R*10, 8)
        return self.buf.tobytes()


def _varint(n: int) -> bytes:
    """Protobuf base-128 varint of a non-negative int."""
    out = bytearray()
    while True:
        out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
        n >>= 7
        if not n:
            return bytes(out)


def _string_field(number: int, text: str) -> bytes:
    """Wire bytes of string field `number` holding `text`."""
    raw = text.encode()
    return _varint((number << 3) | 2) + _varint(len(raw)) + raw


# One FrameTransform's translation (field 4: Vector3 x, y, z) and rotation (field 5: Quaternion x,
# y, z, w), every double written explicitly: 2 + 27 + 2 + 36 bytes.
_POSE_DTYPE = np.dtype([("t_key", "u1"), ("t_len", "u1")]
                       + sum(([(f"tk{i}", "u1"), (f"tv{i}", "<f8")] for i in range(3)), [])
                       + [("r_key", "u1"), ("r_len", "u1")]
                       + sum(([(f"rk{i}", "u1"), (f"rv{i}", "<f8")] for i in range(4)), []))
assert [f.number for f in FrameTransform.DESCRIPTOR.fields] == [1, 2, 3, 4, 5]  # what the packing assumes


class _TransformsEncoder:
    """The robots' foxglove.FrameTransforms assembled from bytes.

    Why: protobuf has no batch setters, and filling ~10 fields of each transform one by one was
    most of a pose frame's `/tf` cost (docs/DESIGN.md "Performance notes"). Here the names' bytes
    are made once, the poses are one vectorized write of (R, 7) doubles, and only the timestamp (a
    varint of varying length) is serialized per frame. Parses to the same message as
    `robot_transforms` (explicit 0.0 doubles are valid protobuf)."""

    def __init__(self, n_task: int, n_relay: int) -> None:
        self.sizes, self.n = (n_task, n_relay), n_task + n_relay
        names = [f"task_{i}" for i in range(n_task)] + [f"relay_{j}" for j in range(n_relay)]
        self.names = [_string_field(2, FRAME) + _string_field(3, c) for c in names]
        rec = np.zeros(self.n, dtype=_POSE_DTYPE)  # (R,)
        rec["t_key"], rec["t_len"] = (4 << 3) | 2, 27
        rec["r_key"], rec["r_len"] = (5 << 3) | 2, 36
        for i in range(3):
            rec[f"tk{i}"] = ((i + 1) << 3) | 1
        for i in range(4):
            rec[f"rk{i}"] = ((i + 1) << 3) | 1
        self.rec = rec

    def encode(self, t: float, xy: np.ndarray, quat: np.ndarray) -> bytes:
        """Serialized FrameTransforms at time t (s) for positions `xy` `(R, 2)`, `quat` `(R, 4)` xyzw."""
        ts = Timestamp()
        ts.FromNanoseconds(_ns(t))
        raw = ts.SerializeToString()
        head = b"\x0a" + _varint(len(raw)) + raw  # field 1, timestamp
        rec = self.rec
        rec["tv0"], rec["tv1"] = xy[:, 0], xy[:, 1]
        for i in range(4):
            rec[f"rv{i}"] = quat[:, i]
        size = _POSE_DTYPE.itemsize
        poses = rec.tobytes()
        out = []
        for k in range(self.n):
            body = head + self.names[k] + poses[k * size:(k + 1) * size]
            out += (b"\x0a", _varint(len(body)), body)  # FrameTransforms.transforms, field 1
        return b"".join(out)


def robot_transforms(f: PoseFrame) -> bytes:
    """foxglove.FrameTransforms, parent `world`, child `task_<i>` / `relay_<j>` for every robot: the
    frame tree a 3D panel needs to follow one robot or draw in its frame (the reference
    `_TransformsEncoder` is held to)."""
    msg = FrameTransforms()
    xy = np.vstack([f.task_xy, f.relay_xy])  # (R, 2)
    quat = pal.yaw_quat_xyzw(np.concatenate([f.task_yaw, f.relay_yaw]))  # (R, 4)
    names = [f"task_{i}" for i in range(len(f.task_xy))] + [f"relay_{j}" for j in range(len(f.relay_xy))]
    ns = _ns(f.t)
    for k, child in enumerate(names):
        tf = msg.transforms.add(parent_frame_id=FRAME, child_frame_id=child)
        tf.timestamp.FromNanoseconds(ns)
        tf.translation.x, tf.translation.y, tf.translation.z = float(xy[k, 0]), float(xy[k, 1]), 0.0
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = (float(v) for v in quat[k])
    return msg.SerializeToString()


class McapRecorder(FileRecorder):
    """Writes a patrol to `path` (.mcap). Call `close()` (or use `with`) to write the summary."""

    kind = "MCAP recorder"

    def __init__(
        self,
        path: str | Path,
        *,
        buildings: Buildings | None = None,
        chunk_bytes: int = 256 * 1024,
        flush_sim_s: float = 5.0,
        flush_wall_s: float = 1.0,
        image_max_px: int | None = pal.IMAGE_MAX_PX,
        metadata: dict[str, str] | None = None,
    ) -> None:
        self.path = Path(path)
        self._image_max_px = image_max_px
        try:
            self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        except OSError as exc:
            raise OSError(f"cannot write MCAP recording {self.path}: {exc.strerror or exc}") from None
        self._writer = Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="relaynet")
        if metadata:  # the run's settings, code version, model checksum: the file explains itself
            self._writer.add_metadata("relaynet.run", {str(k): str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}  # per channel: 1, 2, 3, ... (Foxglove shows gaps and order)
        self._register_channels()
        self._tick = 0
        self._logged_events: set[str] = set()  # texts sent through log_event since the last plan
        self._robots: _RobotsTemplate | None = None
        self._transforms: _TransformsEncoder | None = None
        self._marker = pal.marker_size(pal.scene_extent(buildings)[1])
        f32, u8 = PackedElementField.FLOAT32, PackedElementField.UINT8
        self._points_msg = PointCloud(frame_id=FRAME, point_stride=16)  # reused: only data and stamp change
        self._points_msg.pose.orientation.w = 1.0
        for name, off, typ in [("x", 0, f32), ("y", 4, f32), ("z", 8, f32),
                               ("red", 12, u8), ("green", 13, u8), ("blue", 14, u8), ("alpha", 15, u8)]:  # fmt: skip
            self._points_msg.fields.add(name=name, offset=off, type=typ)
        self._links_cloud = PointCloud()  # the same layout for the links' dots: only data and stamp change
        self._links_cloud.CopyFrom(self._points_msg)
        self._points_key: tuple[int, bytes] | None = None
        self._points_rgba = np.zeros(0, dtype="<f4")
        self._start(flush_sim_s, flush_wall_s)
        root = FrameTransforms()
        tf = root.transforms.add(parent_frame_id=RERUN_ROOT, child_frame_id=FRAME)
        tf.rotation.w = 1.0
        self._write(T_TF, 0.0, root.SerializeToString())
        if buildings is not None:
            self.log_buildings(buildings)

    def _register_channels(self) -> None:
        w = self._writer
        proto = {
            T_BUILDINGS: SceneUpdate, T_ROBOTS: SceneUpdate, T_ROBOT_POINTS: PointCloud, T_LINK_POINTS: PointCloud,
            T_LINKS: SceneUpdate,
            T_METRICS: TeamMetrics, T_IMG_IN: RawImage, T_IMG_OUT: RawImage, T_EVENTS: Log,
            T_TF: FrameTransforms, T_GRID: Grid,
        }  # fmt: skip
        schema_ids: dict[str, int] = {}
        for topic, cls in proto.items():
            name = cls.DESCRIPTOR.full_name
            if name not in schema_ids:
                schema_ids[name] = register_schema(w, cls)
            self._channels[topic] = w.register_channel(topic, "protobuf", schema_ids[name])
        sid = w.register_schema("relaynet.TeamState", "jsonschema", json.dumps(TEAM_STATE_SCHEMA).encode())
        self._channels[T_STATE] = w.register_channel(T_STATE, "json", sid)
        sid = w.register_schema("relaynet.TeamPoses", "jsonschema", json.dumps(TEAM_POSES_SCHEMA).encode())
        self._channels[T_POSES] = w.register_channel(T_POSES, "json", sid)
        sid = w.register_schema(ros2_msgs.SCHEMA_NAME, ros2_msgs.SCHEMA_ENCODING, ros2_msgs.SCHEMA_TEXT.encode())
        self._channels[T_PLOT_LAMBDA2] = w.register_channel(T_PLOT_LAMBDA2, ros2_msgs.ENCODING, sid)

    def _write(self, topic: str, t: float, data: bytes) -> None:
        ns = _ns(t)
        seq = self._sequence.get(topic, 0) + 1
        self._sequence[topic] = seq
        self._writer.add_message(self._channels[topic], log_time=ns, data=data, publish_time=ns, sequence=seq)

    # ---- content --------------------------------------------------------------------

    def log_buildings(self, buildings: Buildings) -> None:
        """Buildings as cubes and the street ground as one flat cube, on their own topic (latched)."""
        self._check_open()
        msg = SceneUpdate()
        e = msg.entities.add(id="buildings", frame_id=FRAME)
        centers = np.asarray(buildings.center_xy, dtype=float).tolist()  # (B, 2)
        halves = np.asarray(buildings.half_size_xy, dtype=float).tolist()  # (B, 2)
        heights = np.asarray(buildings.height, dtype=float).tolist()  # (B,)
        for (cx, cy), (hx, hy), h in zip(centers, halves, heights):
            c = e.cubes.add()
            c.pose.position.x, c.pose.position.y, c.pose.position.z = cx, cy, h / 2.0
            c.pose.orientation.w = 1.0
            c.size.x, c.size.y, c.size.z = 2 * hx, 2 * hy, h
            _set_color(c.color, pal.BUILDING_RGBA)
        gc, gh = pal.scene_extent(buildings)
        g = msg.entities.add(id="ground", frame_id=FRAME).cubes.add()
        g.pose.position.x, g.pose.position.y, g.pose.position.z = float(gc[0]), float(gc[1]), -0.25
        g.pose.orientation.w = 1.0
        g.size.x, g.size.y, g.size.z = float(2 * gh[0]), float(2 * gh[1]), 0.5
        _set_color(g.color, pal.GROUND_RGBA)
        self._write(T_BUILDINGS, 0.0, msg.SerializeToString())

    def log_poses(self, frame: PoseFrame) -> None:
        """Robots as cubes with heading arrows and labels; failed relays grey."""
        self._check_open()
        n, m = len(frame.task_xy), len(frame.relay_xy)
        r = self._robots
        if r is None or not r.fits(frame):
            r = self._robots = _RobotsTemplate(n, m, self._marker, frame.relay_active)
        xy = np.concatenate([frame.task_xy, frame.relay_xy]).astype(np.float64)  # (R, 2)
        q = pal.yaw_quat_xyzw(np.concatenate([frame.task_yaw, frame.relay_yaw]))  # (R, 4)
        self._write(T_ROBOTS, frame.t, r.fill(xy, q))
        self._write(T_ROBOT_POINTS, frame.t, self._robot_points(frame))
        tf = self._transforms
        if tf is None or tf.sizes != (n, m):
            tf = self._transforms = _TransformsEncoder(n, m)
        self._write(T_TF, frame.t, tf.encode(frame.t, xy, q))
        if np.isfinite(frame.lambda2):
            self._write(T_POSES, frame.t, json.dumps(team_poses(frame), separators=(",", ":")).encode())
            self._write(T_PLOT_LAMBDA2, frame.t, ros2_msgs.float64_multi_array([frame.lambda2]))
        self._maybe_push(frame.t)

    def _robot_points(self, f: PoseFrame) -> bytes:
        """All robots as one packed foxglove.PointCloud: x, y, z float32 and r, g, b, a uint8 (16 B)."""
        n, m = len(f.task_xy), len(f.relay_xy)
        active = np.asarray(f.relay_active, dtype=bool)
        key = (n, active.tobytes())
        if key != self._points_key:  # colours as one uint32 per robot, viewed as float32
            rgba = np.vstack([np.tile(np.array(pal.TASK_RGBA, np.uint8), (n, 1)), pal.relay_rgba(active)])  # (R, 4)
            self._points_rgba = rgba.view("<f4").reshape(-1)  # (R,)
            self._points_key = key
        pts = np.empty((n + m, 4), dtype="<f4")  # (R, 4)
        pts[:n, :2] = f.task_xy
        pts[n:, :2] = f.relay_xy
        pts[:, 2] = pal.Z_ROBOT
        pts[:, 3] = self._points_rgba
        msg = self._points_msg
        msg.data = pts.tobytes()
        msg.timestamp.FromNanoseconds(_ns(f.t))
        return msg.SerializeToString()

    def _link_points(self, f: PlanFrame) -> bytes:
        """Every link as dots `LINK_DOT_M` apart, coloured by its rate, in one packed PointCloud
        (rerun's MCAP import draws point clouds but not SceneUpdate lines)."""
        nodes = np.vstack([f.task_xy, f.relay_xy])  # (N + M, 2)
        links = np.asarray(f.links, dtype=int).reshape(-1, 2)  # (E, 2)
        a, b = nodes[links[:, 0]], nodes[links[:, 1]]  # (E, 2) each
        count = np.maximum(2, np.ceil(np.hypot(*(b - a).T) / LINK_DOT_M).astype(int) + 1) if len(links) else np.zeros(0, int)
        edge = np.repeat(np.arange(len(links)), count)  # (D,) link of each dot
        frac = (np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)) / np.repeat(count - 1, count)
        pts = np.empty((len(edge), 4), dtype="<f4")  # (D, 4): x, y, z, rgba
        pts[:, :2] = a[edge] + frac[:, None] * (b[edge] - a[edge])
        pts[:, 2] = pal.Z_LINK
        rgba = pal.rate_rgba(np.asarray(f.link_rate, dtype=float))  # (E, 4) uint8
        pts[:, 3] = np.ascontiguousarray(rgba, dtype=np.uint8).view("<f4").reshape(-1)[edge]
        msg = self._links_cloud
        msg.data = pts.tobytes()
        msg.timestamp.FromNanoseconds(_ns(f.t))
        return msg.SerializeToString()

    def log_plan(self, frame: PlanFrame) -> None:
        """Links (coloured by rate) and targets, the plottable metrics, team state, images, events."""
        self._check_open()
        t = float(frame.t)
        self._tick = int(frame.tick)
        self._write(T_LINKS, t, self._links_msg(frame))
        self._write(T_LINK_POINTS, t, self._link_points(frame))
        metrics = TeamMetrics(
            t=t,
            tick=self._tick,
            lambda2=float(frame.lambda2),
            lambda2_threshold=pal.LAMBDA2_THRESHOLD,
            connected=bool(frame.connected),
            relays_in_use=int(frame.relays_in_use),
            relays_needed=int(frame.relays_needed),
            planner_ms=float(frame.planner_ms),
            power_dbm=float(frame.power_dbm),
        )
        metrics.timestamp.FromNanoseconds(_ns(t))
        self._write(T_METRICS, t, metrics.SerializeToString())
        self._write(T_STATE, t, json.dumps(team_state(frame), separators=(",", ":")).encode())
        for topic, img in ((T_IMG_IN, frame.input_image), (T_IMG_OUT, frame.output_image)):
            if img is not None:
                self._write(topic, t, _raw_image(t, img, self._image_max_px))
        if frame.input_image is not None and frame.output_image is not None and frame.image_extent is not None:
            self._write(T_TF, t, planner_transform(t, frame.image_extent))
            self._write(T_GRID, t, planner_grid(t, frame.input_image, frame.output_image, frame.image_extent,
                                                self._image_max_px))
        for text in frame.events:
            if str(text) not in self._logged_events:  # already sent through log_event: once is enough
                self._log(t, str(text), Log.WARNING)
        self._logged_events.clear()
        self._maybe_push(t)

    def log_event(self, t: float, text: str, level: str = "INFO") -> None:
        """An event as foxglove.Log (shown in Foxglove's Log panel and rerun's text log)."""
        self._check_open()
        lv = {"DEBUG": Log.DEBUG, "INFO": Log.INFO, "WARN": Log.WARNING, "WARNING": Log.WARNING,
              "ERROR": Log.ERROR}.get(level.upper(), Log.INFO)  # fmt: skip
        self._log(float(t), text, lv)
        self._logged_events.add(text)
        self._maybe_push(float(t))

    def _log(self, t: float, text: str, level: int) -> None:
        msg = Log(level=level, message=text, name="relaynet")
        msg.timestamp.FromNanoseconds(_ns(t))
        self._write(T_EVENTS, t, msg.SerializeToString())

    def _links_msg(self, f: PlanFrame) -> bytes:
        """One LINE_LIST with two vertices per link (Foxglove colours per vertex), plus targets."""
        msg = SceneUpdate()
        ns = _ns(f.t)
        e = msg.entities.add(id="links", frame_id=FRAME)
        e.timestamp.FromNanoseconds(ns)
        links = np.asarray(f.links, dtype=np.int64).reshape(-1, 2)  # (E, 2)
        if len(links):
            line = e.lines.add(type=LinePrimitive.LINE_LIST, thickness=3.0, scale_invariant=True)
            line.pose.orientation.w = 1.0
            nodes = np.concatenate([f.task_xy, f.relay_xy]).astype(np.float64)  # (N+M, 2)
            ends = np.column_stack([nodes[links.reshape(-1)], np.full(2 * len(links), pal.Z_LINK)])  # (2E, 3)
            rgba = np.repeat(pal.rate_rgba(np.asarray(f.link_rate).reshape(-1)), 2, axis=0) / 255.0  # (2E, 4)
            line.MergeFromString(_repeated_doubles(_LINE_POINTS, ends) + _repeated_doubles(_LINE_COLORS, rgba))
        tg = msg.entities.add(id="targets", frame_id=FRAME)
        tg.timestamp.FromNanoseconds(ns)
        d = 0.8 * self._marker
        for x, y in np.asarray(f.target_xy, dtype=float).reshape(-1, 2).tolist():
            sp = tg.spheres.add()
            sp.pose.position.x, sp.pose.position.y, sp.pose.position.z = x, y, pal.Z_TARGET
            sp.pose.orientation.w = 1.0
            sp.size.x = sp.size.y = sp.size.z = d
            _set_color(sp.color, pal.TARGET_RGBA)
        return msg.SerializeToString()

    # ---- flushing and lifetime ------------------------------------------------------

    def _push(self) -> None:
        self._writer.flush()  # closes the chunk in progress and writes it out

    def flush(self) -> None:
        """Close the chunk in progress and push it to the OS: it now survives a SIGKILL."""
        self._check_open()
        self._push()
        self._pushed()

    def _finish(self) -> None:
        """Write the summary and footer and close the file."""
        try:
            self._writer.finish()
        finally:
            self._file.close()


def _team_fields(f: PlanFrame | PoseFrame, connected: bool) -> dict[str, Any]:
    """The fields /team/state and /team/poses share (plain JSON types)."""
    return {
        "t": float(f.t),
        "task_xy": np.asarray(f.task_xy, dtype=float).tolist(),
        "relay_xy": np.asarray(f.relay_xy, dtype=float).tolist(),
        "relay_active": np.asarray(f.relay_active, dtype=bool).tolist(),
        "lambda2": float(f.lambda2),
        "connected": bool(connected),
        "power_dbm": float(f.power_dbm),
    }


def team_state(f: PlanFrame) -> dict[str, Any]:
    """The /team/state record for one planning tick."""
    return {**_team_fields(f, f.connected), "tick": int(f.tick), "relays_in_use": int(f.relays_in_use)}


def team_poses(f: PoseFrame) -> dict[str, Any]:
    """The /team/poses record for one control step."""
    return {**_team_fields(f, f.lambda2 > pal.LAMBDA2_THRESHOLD), "feasible": bool(f.feasible)}


def _raw_image(t: float, img: np.ndarray, max_px: int | None) -> bytes:
    """(H, W) floats in [0, 1] as a mono8 foxglove.RawImage (block-averaged to <= max_px)."""
    u8 = pal.image_u8(img, max_px)  # (H', W')
    msg = RawImage(frame_id="planner", width=u8.shape[1], height=u8.shape[0], encoding="mono8", step=u8.shape[1])
    msg.data = u8.tobytes()
    msg.timestamp.FromNanoseconds(_ns(t))
    return msg.SerializeToString()


def planner_transform(t: float, extent: tuple[float, float, float, float]) -> bytes:
    """foxglove.FrameTransforms with one transform, `world` -> `planner` (the images' centre)."""
    msg = FrameTransforms()
    tf = msg.transforms.add(parent_frame_id=FRAME, child_frame_id=PLANNER_FRAME)
    tf.timestamp.FromNanoseconds(_ns(t))
    tf.translation.x, tf.translation.y = 0.5 * (extent[0] + extent[1]), 0.5 * (extent[2] + extent[3])
    tf.translation.z = GRID_Z
    tf.rotation.w = 1.0
    return msg.SerializeToString()


def planner_grid(t: float, inp: np.ndarray, out: np.ndarray, extent: tuple[float, float, float, float],
                 max_px: int | None) -> bytes:
    """The planner's input and output `(H, W)` as a foxglove.Grid in the `planner` frame, cells in
    metres: uint8 fields `planner` (their pixelwise max, what the evaluation plots show),
    `input` and `output`; grid rows run along +y, so image row 0 (the top, +y) is the last row."""
    a, b = pal.image_u8(inp, max_px), pal.image_u8(out, max_px)  # (H', W') each
    cells = np.stack([np.maximum(a, b), a, b], axis=-1)[::-1]  # (H', W', 3), row 0 at -y
    h, w = cells.shape[:2]
    width, height = extent[1] - extent[0], extent[3] - extent[2]
    msg = Grid(frame_id=PLANNER_FRAME, column_count=w, row_stride=3 * w, cell_stride=3)
    msg.timestamp.FromNanoseconds(_ns(t))
    msg.pose.position.x, msg.pose.position.y = -0.5 * width, -0.5 * height  # the grid's corner
    msg.pose.orientation.w = 1.0
    msg.cell_size.x, msg.cell_size.y = width / w, height / h
    for k, name in enumerate(("planner", "input", "output")):
        msg.fields.add(name=name, offset=k, type=PackedElementField.UINT8)
    msg.data = np.ascontiguousarray(cells).tobytes()
    return msg.SerializeToString()
