"""Recorders: both files reopen, hold what was logged, and survive the ways a patrol can end.

A 60 s synthetic patrol (5 task robots, 5 relays, relay 2 fails at 20 s, 64 px planner
images) is recorded once per module; each test reads it back a different way.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from sim.frames import PlanFrame, PoseFrame
from sim.recorders import open_recorders, readback
from sim.recorders import palette as pal
from sim.recorders.mcap_recorder import McapRecorder
from sim.recorders.rerun_recorder import ENTITY_PATHS, RerunRecorder
from sim.recorders.synthetic import SyntheticPatrol

REPO = Path(__file__).resolve().parents[1]
PATROL = SyntheticPatrol(n_task=5, n_relay=5, duration_s=60.0, fail_relay=2, fail_at_s=20.0, image_px=64)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("rec") / "nested" / "folder"  # created by open_recorders
    frames = list(PATROL.frames())
    poses = [f for f in frames if isinstance(f, PoseFrame)]
    plans = [f for f in frames if isinstance(f, PlanFrame)]
    with open_recorders(out, "synthetic", PATROL.buildings, PATROL.n_task, PATROL.n_relay) as rec:
        for f in frames:
            if isinstance(f, PlanFrame) and f.events:
                for e in f.events:  # what sim/patrol.py does: log_event and PlanFrame.events
                    rec.log_event(f.t, e)
            (rec.log_plan if isinstance(f, PlanFrame) else rec.log_poses)(f)
        rec.log_event(PATROL.duration_s, "patrol finished")
    return {"paths": rec.paths, "poses": poses, "plans": plans}


# ---- the finished files -------------------------------------------------------------------


def test_both_files_exist_reopen_and_verify(recorded: dict) -> None:
    paths = recorded["paths"]
    assert set(paths) == {"rrd", "mcap"}
    assert paths["rrd"].stat().st_size > 0 and paths["mcap"].stat().st_size > 0
    assert readback.verify_rrd(paths["rrd"]), "rerun rrd verify rejected the recording"
    assert readback.mcap_summary(paths["mcap"])["complete"]


def test_rrd_holds_every_entity(recorded: dict) -> None:
    found = readback.rrd_entity_paths(recorded["paths"]["rrd"])
    missing = {"/" + e for e in ENTITY_PATHS} - found
    assert not missing, f"entities missing from the rrd: {sorted(missing)}"


def test_rrd_scalars_round_trip(recorded: dict) -> None:
    plans = recorded["plans"]
    t, lam = readback.rrd_scalars(recorded["paths"]["rrd"], "metrics/lambda2")
    np.testing.assert_allclose(t, [p.t for p in plans], atol=1e-9)
    np.testing.assert_allclose(lam, [p.lambda2 for p in plans], rtol=0, atol=0)
    _, in_use = readback.rrd_scalars(recorded["paths"]["rrd"], "metrics/relays_in_use")
    np.testing.assert_array_equal(in_use, [p.relays_in_use for p in plans])
    _, thr = readback.rrd_scalars(recorded["paths"]["rrd"], "metrics/lambda2_threshold")
    assert np.all(thr == pal.LAMBDA2_THRESHOLD)
    assert readback.rrd_end_time(recorded["paths"]["rrd"]) == pytest.approx(PATROL.duration_s)


def test_mcap_lists_foxglove_schemas_and_team_state(recorded: dict) -> None:
    s = readback.mcap_summary(recorded["paths"]["mcap"])
    ch = s["channels"]
    expect = {
        "/scene/buildings": "foxglove.SceneUpdate",
        "/scene/robots": "foxglove.SceneUpdate",
        "/scene/links": "foxglove.SceneUpdate",
        "/robots/points": "foxglove.PointCloud",
        "/links/points": "foxglove.PointCloud",
        "/planner/input_image": "foxglove.RawImage",
        "/planner/output_image": "foxglove.RawImage",
        "/planner/grid": "foxglove.Grid",
        "/events": "foxglove.Log",
        "/team/metrics": "relaynet.TeamMetrics",
        "/team/state": "relaynet.TeamState",
    }
    assert {k: ch[k]["schema"] for k in expect} == expect
    assert ch["/team/state"]["encoding"] == "json"
    assert all(ch[k]["encoding"] == "protobuf" for k in expect if k != "/team/state")
    n_plan, n_pose = len(recorded["plans"]), len(recorded["poses"])
    assert ch["/team/state"]["messages"] == n_plan
    assert ch["/team/metrics"]["messages"] == n_plan
    assert ch["/scene/robots"]["messages"] == n_pose
    assert ch["/scene/buildings"]["messages"] == 1


def test_team_state_round_trips(recorded: dict) -> None:
    states = readback.read_team_state(recorded["paths"]["mcap"])
    plans = recorded["plans"]
    assert len(states) == len(plans)
    for s, p in zip(states, plans):
        assert {"t", "task_xy", "relay_xy", "lambda2", "connected", "power_dbm"} <= set(s)
        assert s["t"] == p.t and s["tick"] == p.tick
        np.testing.assert_array_equal(np.array(s["task_xy"]), p.task_xy)  # JSON floats are exact
        np.testing.assert_array_equal(np.array(s["relay_xy"]), p.relay_xy)
        assert s["lambda2"] == p.lambda2 and s["connected"] == p.connected and s["power_dbm"] == p.power_dbm
        assert s["relay_active"] == p.relay_active.tolist()


def test_team_state_schema_is_registered(recorded: dict) -> None:
    with open(recorded["paths"]["mcap"], "rb") as f:
        summary = make_reader(f).get_summary()
    schema = next(s for s in summary.schemas.values() if s.name == "relaynet.TeamState")
    assert schema.encoding == "jsonschema"
    required = set(json.loads(schema.data)["required"])
    assert required == {"t", "task_xy", "relay_xy", "lambda2", "connected", "power_dbm"}


def _decoded(path: Path, topic: str) -> list:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [m for _, _, _, m in reader.iter_decoded_messages(topics=[topic])]


def test_mcap_metrics_are_numeric_protobuf(recorded: dict) -> None:
    msgs = _decoded(recorded["paths"]["mcap"], "/team/metrics")
    np.testing.assert_array_equal([m.lambda2 for m in msgs], [p.lambda2 for p in recorded["plans"]])
    assert all(m.lambda2_threshold == pal.LAMBDA2_THRESHOLD for m in msgs)
    assert [m.connected for m in msgs] == [p.connected for p in recorded["plans"]]


def test_mcap_robot_poses_and_failed_relay_colour(recorded: dict) -> None:
    """The robots' SceneUpdate is patched in place per frame: decode it and compare."""
    msgs = _decoded(recorded["paths"]["mcap"], "/scene/robots")
    poses = recorded["poses"]
    for k in (0, len(poses) // 3, len(poses) - 1):
        task, relay = msgs[k].entities
        xy = np.array([[c.pose.position.x, c.pose.position.y] for c in task.cubes])
        np.testing.assert_allclose(xy, poses[k].task_xy, atol=1e-9)
        xy = np.array([[c.pose.position.x, c.pose.position.y] for c in relay.cubes])
        np.testing.assert_allclose(xy, poses[k].relay_xy, atol=1e-9)
        qz = np.array([c.pose.orientation.z for c in relay.cubes])
        np.testing.assert_allclose(qz, np.sin(poses[k].relay_yaw / 2), atol=1e-9)
    grey = tuple(v / 255 for v in pal.RELAY_OFF_RGBA[:3])
    before, after = msgs[0].entities[1].cubes[2].color, msgs[-1].entities[1].cubes[2].color
    assert (before.r, before.g, before.b) != pytest.approx(grey)
    assert (after.r, after.g, after.b) == pytest.approx(grey)


def test_links_and_targets(recorded: dict) -> None:
    """Link vertices are packed with numpy into protobuf wire bytes: decode and compare."""
    msgs = _decoded(recorded["paths"]["mcap"], "/scene/links")
    assert len(msgs) == len(recorded["plans"])
    for m, p in zip(msgs, recorded["plans"]):
        links, targets = m.entities
        assert len(targets.spheres) == len(p.target_xy)
        if not len(p.links):
            assert not links.lines
            continue
        (line,) = links.lines
        nodes = np.concatenate([p.task_xy, p.relay_xy])  # (N+M, 2)
        xy = np.array([[q.x, q.y] for q in line.points])  # (2E, 2)
        np.testing.assert_array_equal(xy, nodes[p.links.reshape(-1)])
        rgb = np.array([[c.r, c.g, c.b] for c in line.colors])[::2] * 255  # (E, 3)
        np.testing.assert_allclose(rgb, pal.rate_rgba(p.link_rate)[:, :3], atol=1e-9)


def test_events_recorded_once(recorded: dict) -> None:
    """sim/patrol.py passes an event through log_event and PlanFrame.events: keep one copy."""
    logs = _decoded(recorded["paths"]["mcap"], "/events")
    texts = [m.message for m in logs]
    assert texts.count("relay 2 failed") == 1 and texts.count("patrol finished") == 1


def test_rerun_reads_the_mcap(recorded: dict, tmp_path: Path) -> None:
    """The rerun viewer's MCAP loader turns the robots' point cloud into Points3D."""
    out = tmp_path / "converted.rrd"
    res = subprocess.run(
        [readback.rerun_cli(), "mcap", "convert", str(recorded["paths"]["mcap"]), "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr[-500:]
    import rerun.chunk as rrc

    columns: set[str] = set()
    for ch in rrc.RrdReader(out).stream():
        if ch.entity_path in ("/robots/points", "/planner/input_image", "/events"):
            columns |= set(ch.to_record_batch().schema.names)
    assert {"Points3D:positions", "Points3D:colors", "Image:buffer", "TextLog:text"} <= columns


def test_rerun_plots_lambda2_from_the_mcap(recorded: dict, tmp_path: Path) -> None:
    """rerun's MCAP importer turns `/plots/lambda2` into Scalars: λ2 at every control step, in order."""
    out = tmp_path / "converted.rrd"
    res = subprocess.run([readback.rerun_cli(), "mcap", "convert", str(recorded["paths"]["mcap"]), "-o", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-500:]
    import rerun.chunk as rrc

    times, values = [], []
    for ch in rrc.RrdReader(out).stream():
        if ch.entity_path == "/plots/lambda2" and not ch.is_static:
            batch = ch.to_record_batch()
            if "Scalars:scalars" in batch.schema.names:
                times += batch.column("message_log_time").cast("int64").to_pylist()
                values += [v[0] for v in batch.column("Scalars:scalars").to_pylist()]
    want = [f.lambda2 for f in recorded["poses"]]
    assert len(values) == len(want) > 100
    order = np.argsort(times, kind="stable")
    np.testing.assert_allclose(np.asarray(values)[order], want)
    assert np.ptp(want) > 0.01  # a curve, not a constant


def test_lambda2_channel_decodes_as_ros2_float64_multi_array(recorded: dict) -> None:
    """An independent CDR decoder (Foxglove's mcap-ros2-support) reads our hand-encoded messages."""
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    with open(recorded["paths"]["mcap"], "rb") as fh:
        msgs = list(make_reader(fh, decoder_factories=[Ros2DecoderFactory()]).iter_decoded_messages(topics=["/plots/lambda2"]))
    assert msgs and msgs[0].schema.name == "std_msgs/msg/Float64MultiArray"
    assert msgs[0].channel.message_encoding == "cdr"
    got = np.array([list(m.decoded_message.data) for m in msgs])  # (T, 1)
    np.testing.assert_allclose(got[:, 0], [f.lambda2 for f in recorded["poses"]])
    assert [m.message.log_time for m in msgs] == [round(f.t * 1e9) for f in recorded["poses"]]


def _record_rrd(path: Path, compact: bool) -> None:
    with RerunRecorder(path, buildings=PATROL.buildings, compact=compact) as rec:
        for f in PATROL.frames():
            (rec.log_plan if isinstance(f, PlanFrame) else rec.log_poses)(f)


def _rrd_rows(path: Path) -> dict[str, int]:
    """Temporal rows per entity."""
    import rerun.chunk as rrc

    rows: dict[str, int] = {}
    for ch in rrc.RrdReader(path).stream():
        if not ch.is_static:
            rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.to_record_batch().num_rows
    return rows


def test_closing_compacts_the_rrd_and_keeps_every_row(tmp_path: Path) -> None:
    """close() rewrites the streamed file with fewer, larger chunks; nothing is lost."""
    import rerun.chunk as rrc

    _record_rrd(tmp_path / "streamed.rrd", compact=False)
    _record_rrd(tmp_path / "compacted.rrd", compact=True)
    n_chunks = [sum(1 for _ in rrc.RrdReader(tmp_path / f).stream()) for f in ("streamed.rrd", "compacted.rrd")]
    assert n_chunks[1] < n_chunks[0] / 3, n_chunks
    assert _rrd_rows(tmp_path / "compacted.rrd") == _rrd_rows(tmp_path / "streamed.rrd")
    for ent in ("metrics/lambda2", "metrics/relays_needed"):
        a, b = (readback.rrd_scalars(tmp_path / f, ent) for f in ("streamed.rrd", "compacted.rrd"))
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    assert readback.verify_rrd(tmp_path / "compacted.rrd")
    assert not list(tmp_path.glob(".*.tmp")), "the compaction left its temporary file behind"


def test_failed_compaction_keeps_the_streamed_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from sim.recorders import rerun_recorder

    path = tmp_path / "p.rrd"
    _record_rrd(path, compact=False)
    before = path.read_bytes()
    monkeypatch.setattr(readback, "rerun_cli", lambda: str(tmp_path / "no-such-rerun"))
    assert rerun_recorder.compact_rrd(path) is False
    assert path.read_bytes() == before
    assert not list(tmp_path.glob(".*.tmp"))


def test_planner_images_are_block_averaged_to_128_px() -> None:
    img = np.zeros((256, 256))
    img[100:104, 40:44] = 1.0  # a 4x4 spot -> a 2x2 spot
    small = pal.image_u8(img)
    assert small.shape == (128, 128) and small.dtype == np.uint8
    assert small[50:52, 20:22].min() == 255 and small.sum() == 4 * 255
    assert pal.image_u8(img, None).shape == (256, 256)
    assert pal.image_u8(np.full((64, 64), 2.0)).max() == 255  # clipped to [0, 1]
    # what the patrol's planner process sends already converted comes through as it is
    assert pal.image_u8(small.copy()).tobytes() == small.tobytes()
    direct = pal.image_u8(np.random.default_rng(0).random((256, 256)), 64)
    via_u8 = pal.image_u8(pal.image_u8(np.random.default_rng(0).random((256, 256))), 64)  # smaller than sent
    assert via_u8.shape == direct.shape and np.abs(via_u8.astype(int) - direct.astype(int)).max() <= 1


# ---- errors a user can cause --------------------------------------------------------------


def test_unwritable_folder_is_one_line_error(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(OSError) as err:
        open_recorders(blocker / "recordings", "x", PATROL.buildings, 5, 5)
    msg = str(err.value)
    assert "\n" not in msg and str(blocker / "recordings") in msg


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder_is_one_line_error(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(OSError) as err:
            open_recorders(ro, "x", PATROL.buildings, 5, 5)
        assert "\n" not in str(err.value) and str(ro) in str(err.value)
    finally:
        ro.chmod(0o700)


def test_recorder_on_missing_folder_is_one_line_oserror(tmp_path: Path) -> None:
    for cls, name in ((RerunRecorder, "x.rrd"), (McapRecorder, "x.mcap")):
        with pytest.raises(OSError) as err:
            cls(tmp_path / "missing" / name)
        assert "\n" not in str(err.value) and str(tmp_path / "missing" / name) in str(err.value)


def test_bad_name_and_closed_recorder(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="plain file name"):
        open_recorders(tmp_path, "sub/dir", PATROL.buildings, 5, 5)
    for rec in (McapRecorder(tmp_path / "c.mcap"), RerunRecorder(tmp_path / "c.rrd")):
        rec.close()
        rec.close()  # idempotent
        with pytest.raises(ValueError, match="closed"):
            rec.log_poses(PATROL.pose(0.0))


# ---- a patrol that ends badly ---------------------------------------------------------------

CHILD = textwrap.dedent(
    """
    import os, signal, sys, time
    from sim.frames import PlanFrame
    from sim.recorders import open_recorders
    from sim.recorders.synthetic import SyntheticPatrol

    mode, out = sys.argv[1], sys.argv[2]
    sp = SyntheticPatrol(duration_s=40.0)
    stop_at = 12.0
    rec = open_recorders(out, "p", sp.buildings, sp.n_task, sp.n_relay, flush_sim_s=1.0)
    def run():
        for f in sp.frames():
            (rec.log_plan if isinstance(f, PlanFrame) else rec.log_poses)(f)
            if f.t >= stop_at and isinstance(f, PlanFrame):
                print(f.t, flush=True)
                return
    if mode == "sigterm":
        with rec:
            run()
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(10)
    elif mode == "keyboardinterrupt":  # no `with`: the atexit hook must finish the files
        run()
        raise KeyboardInterrupt
    else:  # sigkill, a second after the last frame (rerun writes on a background thread)
        run()
        time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGKILL)
    """
)


def _run_child(mode: str, out: Path) -> tuple[int, float]:
    script = out.parent / f"child_{mode}.py"
    script.write_text(CHILD)
    res = subprocess.run(
        [sys.executable, str(script), mode, str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "RERUN_ANALYTICS": "0"},
    )
    assert res.stdout.strip(), f"child logged nothing: {res.stderr[-800:]}"
    return res.returncode, float(res.stdout.split()[-1])


@pytest.mark.parametrize("mode", ["sigterm", "keyboardinterrupt"])
def test_interrupted_patrol_finishes_both_files(mode: str, tmp_path: Path) -> None:
    rc, t_last = _run_child(mode, tmp_path / "out")
    assert rc == (143 if mode == "sigterm" else -2)  # an uncaught Ctrl-C ends the process by SIGINT
    rrd, mcap = tmp_path / "out" / "p.rrd", tmp_path / "out" / "p.mcap"
    assert readback.verify_rrd(rrd)
    assert readback.rrd_end_time(rrd) == pytest.approx(t_last)
    summary = readback.mcap_summary(mcap)
    assert summary["complete"], "the MCAP summary was not written"
    assert summary["end_time_s"] == pytest.approx(t_last)


def test_killed_patrol_keeps_all_but_the_last_second(tmp_path: Path) -> None:
    """SIGKILL: nothing runs. The guarantee is the flush bound: at most `flush_sim_s` (1 s here)
    of simulated time is lost, in both files; neither file is finished."""
    rc, t_last = _run_child("sigkill", tmp_path / "out")
    assert rc == -9
    rrd, mcap = tmp_path / "out" / "p.rrd", tmp_path / "out" / "p.mcap"
    # rrd: no footer, so `rerun rrd verify` refuses it; the stream is intact and repairable.
    assert not readback.verify_rrd(rrd)
    assert readback.rrd_end_time(rrd) >= t_last - 1.0 - 1e-6
    fixed = readback.repair_rrd(rrd, tmp_path / "repaired.rrd")
    assert readback.verify_rrd(fixed)
    # MCAP: no summary; a stream reader recovers every message of every completed chunk.
    summary = readback.mcap_summary(mcap)
    assert not summary["complete"]
    states = readback.read_team_state(mcap)
    ticks = [s["tick"] for s in states]
    assert ticks == list(range(len(ticks))), "recovered ticks have a gap"
    assert states[-1]["t"] >= t_last - 1.0 - 1e-6
    expect = [PATROL.plan(s["t"], s["tick"]) for s in states[-3:]]
    for s, p in zip(states[-3:], expect):
        np.testing.assert_array_equal(np.array(s["task_xy"]), p.task_xy)


def test_truncated_mcap_recovers_every_completed_chunk(recorded: dict, tmp_path: Path) -> None:
    """Cut the finished MCAP mid-file: the reader returns exactly the messages of the chunks
    that end before the cut (what survives a SIGKILL), none of the torn one."""
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    data = recorded["paths"]["mcap"].read_bytes()
    with open(recorded["paths"]["mcap"], "rb") as f:
        index = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    per_chunk = []  # messages in each chunk, in file order
    for rec in StreamReader(recorded["paths"]["mcap"].open("rb"), emit_chunks=True).records:
        if isinstance(rec, Chunk):
            per_chunk.append(sum(isinstance(r, Message) for r in breakup_chunk(rec)))
    assert len(per_chunk) == len(index) > 3
    for k in (1, len(index) // 2, len(index) - 1):
        c = index[k]
        cut = c.chunk_start_offset + c.chunk_length // 2  # inside chunk k
        torn = tmp_path / f"torn_{k}.mcap"
        torn.write_bytes(data[:cut])
        s = readback.mcap_summary(torn)
        assert not s["complete"]
        assert s["messages"] == sum(per_chunk[:k])


def test_mcap_frame_tree_places_every_robot(recorded: dict) -> None:
    """`/tf` (foxglove.FrameTransforms) at every pose sample: world -> task_i / relay_j at the robot's
    position and heading, so a 3D panel can follow a robot."""
    poses = recorded["poses"]
    with open(recorded["paths"]["mcap"], "rb") as f:
        msgs = [dec for _, _, _, dec in make_reader(f, decoder_factories=[DecoderFactory()])
                .iter_decoded_messages(topics=["/tf"])]
    planner = [m for m in msgs if [t.child_frame_id for t in m.transforms] == ["planner"]]
    assert len(planner) == len(recorded["plans"])  # world -> planner at every tick with images
    root = [m for m in msgs if [t.child_frame_id for t in m.transforms] == ["world"]]
    assert len(root) == 1 and root[0].transforms[0].parent_frame_id == "tf#/"  # rerun's 3D root -> world
    msgs = [m for m in msgs if m not in planner and m not in root]
    assert len(msgs) == len(poses)
    for frame, msg in zip(poses[::50], msgs[::50]):
        xy = np.vstack([frame.task_xy, frame.relay_xy])
        yaw = np.concatenate([frame.task_yaw, frame.relay_yaw])
        assert [t.child_frame_id for t in msg.transforms] == (
            [f"task_{i}" for i in range(len(frame.task_xy))] + [f"relay_{j}" for j in range(len(frame.relay_xy))])
        assert all(t.parent_frame_id == "world" for t in msg.transforms)
        got = np.array([[t.translation.x, t.translation.y] for t in msg.transforms])
        np.testing.assert_allclose(got, xy, atol=1e-9)
        q = np.array([[t.rotation.z, t.rotation.w] for t in msg.transforms])
        np.testing.assert_allclose(2 * np.arctan2(q[:, 0], q[:, 1]), np.angle(np.exp(1j * yaw)), atol=1e-9)


@pytest.mark.parametrize("n_task, n_relay, t", [(5, 5, 12.3), (3, 16, 0.0), (12, 0, 179.95), (1, 1, 1.0e5)])
def test_mcap_frame_tree_bytes_parse_as_the_message_built_field_by_field(n_task: int, n_relay: int, t: float) -> None:
    """The `/tf` encoder that writes bytes directly gives the message protobuf builds, timestamps
    whose varints change length (t = 0 has no nanoseconds at all) included."""
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    from sim.recorders.mcap_recorder import _TransformsEncoder, robot_transforms

    rng = np.random.default_rng(n_task + n_relay)
    f = PoseFrame(t=t, task_xy=rng.normal(size=(n_task, 2)) * 100, task_yaw=rng.normal(size=n_task),
                  relay_xy=rng.normal(size=(n_relay, 2)) * 100, relay_yaw=rng.normal(size=n_relay),
                  relay_active=np.ones(n_relay, dtype=bool))
    xy = np.concatenate([f.task_xy, f.relay_xy])  # (R, 2)
    quat = pal.yaw_quat_xyzw(np.concatenate([f.task_yaw, f.relay_yaw]))  # (R, 4)
    fast = FrameTransforms.FromString(_TransformsEncoder(n_task, n_relay).encode(t, xy, quat))
    assert fast == FrameTransforms.FromString(robot_transforms(f))
    assert len(fast.transforms) == n_task + n_relay


def test_mcap_planner_grid_sits_on_the_map(recorded: dict) -> None:
    """The planner images as a foxglove.Grid in the `planner` frame: every task robot lies on a
    bright `input` cell, far corners are dark, and `output` shows the targets."""
    grids = readback.read_planner_grids(recorded["paths"]["mcap"])
    plans = recorded["plans"]
    assert [g.t for g in grids] == [p.t for p in plans]
    for g, p in zip(grids[::7], plans[::7]):
        assert (g.value_at("input", p.task_xy) > 200).all()
        assert (g.value_at("output", p.target_xy) > 200).all()
        assert (g.value_at("planner", p.task_xy) >= g.value_at("input", p.task_xy)).all()
        far = g.corner_xy + 0.5 * g.cell_m  # the grid's own corner cell, > 8 blob widths from the robots
        if np.linalg.norm(np.vstack([p.task_xy, p.target_xy]) - far, axis=1).min() > 30.0:
            assert g.value_at("input", far[None])[0] == 0


def test_both_recorders_are_recorders(recorded: dict, tmp_path: Path) -> None:
    """The fan-out's seam is the `Recorder` protocol; a closed recorder refuses records by name."""
    from sim.recorders.base import Recorder
    from sim.recorders.mcap_recorder import McapRecorder
    from sim.recorders.rerun_recorder import RerunRecorder

    for cls, suffix in ((McapRecorder, ".mcap"), (RerunRecorder, ".rrd")):
        r = cls(tmp_path / f"x{suffix}")
        assert isinstance(r, Recorder) and not r.closed
        r.close()
        r.close()  # idempotent
        assert r.closed
        with pytest.raises(ValueError, match=f"x{suffix}.* is closed"):
            r.log_event(0.0, "late")
