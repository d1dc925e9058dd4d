"""Recorders: watch a patrol and write it to a rerun `.rrd` and an MCAP file; they never steer.

    with open_recorders(out_dir, "patrol", buildings, n_task=5, n_relay=5) as rec:
        rec.log_poses(pose_frame)   # ~10 Hz
        rec.log_plan(plan_frame)    # every planning tick
        rec.log_event(t, "relay 3 failed")
    rec.paths  # {"rrd": Path(...), "mcap": Path(...)}

Reading them back (tests, headless checks): `sim.recorders.readback`.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from types import TracebackType

from sim.frames import Buildings, PlanFrame, PoseFrame


class Recorders:
    """Fans every record out to the open recorders; closing finishes every file."""

    def __init__(self, recorders: dict[str, object], paths: dict[str, Path]) -> None:
        self._recorders = recorders  # kind -> RerunRecorder | McapRecorder
        self.paths = paths

    def log_poses(self, frame: PoseFrame) -> None:
        for r in self._recorders.values():
            r.log_poses(frame)  # type: ignore[attr-defined]

    def log_plan(self, frame: PlanFrame) -> None:
        for r in self._recorders.values():
            r.log_plan(frame)  # type: ignore[attr-defined]

    def log_event(self, t: float, text: str) -> None:
        for r in self._recorders.values():
            r.log_event(t, text)  # type: ignore[attr-defined]

    def close(self) -> None:
        """Finish every file, even if one of them fails; re-raises the first failure."""
        first: BaseException | None = None
        for r in self._recorders.values():
            try:
                r.close()  # type: ignore[attr-defined]
            except BaseException as exc:  # noqa: BLE001 (finish the others first)
                first = first or exc
        if first is not None:
            raise first

    def __enter__(self) -> Recorders:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def writable_dir(out_dir: Path) -> Path:
    """Create out_dir and prove it is writable, or raise one line naming the folder."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise NotADirectoryError(f"recording folder {out_dir} exists and is not a folder") from None
    except OSError as exc:
        raise OSError(f"cannot create recording folder {out_dir}: {exc.strerror or exc}") from None
    try:
        with tempfile.NamedTemporaryFile(dir=out_dir, prefix=".write-test-"):
            pass
    except OSError as exc:
        raise PermissionError(f"recording folder {out_dir} is not writable: {exc.strerror or exc}") from None
    return out_dir


def open_recorders(
    out_dir: str | os.PathLike[str],
    name: str,
    buildings: Buildings,
    n_task: int,
    n_relay: int,
    rrd: bool = True,
    mcap: bool = True,
    *,
    flush_sim_s: float = 5.0,
    flush_wall_s: float = 1.0,
) -> Recorders:
    """Open `<out_dir>/<name>.rrd` and/or `<out_dir>/<name>.mcap`; use as a context manager.

    n_task and n_relay are the team sizes the patrol starts with (checked, and used for
    nothing else: the recorders follow whatever sizes the frames carry).
    Both recorders push what they buffered to the OS every `flush_sim_s` of simulated time
    or `flush_wall_s` of wall time (checked at each log call), whichever comes first: that
    bounds what a SIGKILL loses. Larger values cost less (a flush is ~6 ms of rerun calls).
    """
    if not name or Path(name).name != name or name in (".", ".."):
        raise ValueError(f"recording name {name!r} must be a plain file name (no folders)")
    if n_task < 1 or n_relay < 0:
        raise ValueError(f"team sizes must be n_task >= 1 and n_relay >= 0, got {n_task} and {n_relay}")
    folder = writable_dir(Path(out_dir))
    # Imported here: rerun is a heavy import and a caller may want only the MCAP file.
    recorders: dict[str, object] = {}
    paths: dict[str, Path] = {}
    try:
        if rrd:
            from sim.recorders.rerun_recorder import RerunRecorder

            paths["rrd"] = folder / f"{name}.rrd"
            recorders["rrd"] = RerunRecorder(
                paths["rrd"], buildings=buildings, flush_sim_s=flush_sim_s, flush_wall_s=flush_wall_s
            )
        if mcap:
            from sim.recorders.mcap_recorder import McapRecorder

            paths["mcap"] = folder / f"{name}.mcap"
            recorders["mcap"] = McapRecorder(
                paths["mcap"], buildings=buildings, flush_sim_s=flush_sim_s, flush_wall_s=flush_wall_s
            )
    except BaseException:
        Recorders(recorders, paths).close()
        raise
    return Recorders(recorders, paths)


__all__ = ["Recorders", "open_recorders", "writable_dir"]
