"""The recorder process: the same files as recording in process, and its errors as one line in the parent."""

from __future__ import annotations

import os
import signal
import threading
from multiprocessing.connection import Pipe
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from sim.frames import PlanFrame, PoseFrame
from sim.recorders import background, open_recorders, readback
from sim.child_process import Child, ChildGone
from sim.recorders.background import BackgroundRecorders
from sim.recorders.synthetic import SyntheticPatrol

PATROL = SyntheticPatrol(n_task=3, n_relay=3, duration_s=10.0, fail_relay=1, fail_at_s=4.0, image_px=32)


def _log(rec: object, frames: list) -> None:
    for f in frames:
        if isinstance(f, PlanFrame):
            rec.log_plan(f)
            for e in f.events:
                rec.log_event(f.t, e)
        elif isinstance(f, PoseFrame):
            rec.log_poses(f)


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    return readback.read_mcap(path).messages


def test_the_recorder_process_writes_what_recording_in_process_writes(tmp_path: Path) -> None:
    frames = list(PATROL.frames())
    with open_recorders(tmp_path / "a", "run", PATROL.buildings, PATROL.n_task, PATROL.n_relay) as rec:
        _log(rec, frames)
    bg = BackgroundRecorders.spawn().open(tmp_path / "b", "run", PATROL.buildings, PATROL.n_task, PATROL.n_relay)
    with bg:
        _log(bg, frames)
    assert bg.paths == {"rrd": tmp_path / "b" / "run.rrd", "mcap": tmp_path / "b" / "run.mcap"}
    assert _messages(tmp_path / "a" / "run.mcap") == _messages(tmp_path / "b" / "run.mcap")
    assert readback.verify_rrd(bg.paths["rrd"])
    with open(bg.paths["mcap"], "rb") as f:  # finished: a seeking reader gets the summary
        assert make_reader(f).get_summary().statistics.message_count == len(_messages(bg.paths["mcap"]))
    assert not (tmp_path / "b" / ".run.lock").exists()
    assert bg._child.proc.returncode == 0


@pytest.mark.skipif(not hasattr(os, "getpriority"), reason="no os.getpriority on this OS")
def test_the_recorder_process_yields_the_cpu_to_the_loop(tmp_path: Path) -> None:
    """The recorder runs at a lower priority than the loop that spawned it (and its threads too:
    rerun's encoder threads start after it lowered its own)."""
    bg = BackgroundRecorders.spawn().open(tmp_path, "run", PATROL.buildings, PATROL.n_task, PATROL.n_relay)
    with bg:
        pid = bg._child.proc.pid
        mine = os.getpriority(os.PRIO_PROCESS, 0)
        want = min(19, mine + background.RECORDER_NICE)
        assert os.getpriority(os.PRIO_PROCESS, pid) == want
        threads = list((Path("/proc") / str(pid) / "task").iterdir()) if Path("/proc").is_dir() else []
        for tid in threads:
            assert os.getpriority(os.PRIO_PROCESS, int(tid.name)) == want
    assert os.getpriority(os.PRIO_PROCESS, 0) == mine


def test_open_errors_come_back_as_the_same_one_line_exception(tmp_path: Path) -> None:
    (tmp_path / "run.mcap").write_bytes(b"an earlier recording")
    with pytest.raises(FileExistsError, match="exists; pass --overwrite"):
        BackgroundRecorders.spawn().open(tmp_path, "run", PATROL.buildings, PATROL.n_task, PATROL.n_relay)
    assert (tmp_path / "run.mcap").read_bytes() == b"an earlier recording"
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError, match="is not a folder"):
        BackgroundRecorders.spawn().open(tmp_path / "file", "run", PATROL.buildings, PATROL.n_task, PATROL.n_relay)


def test_a_recorder_process_that_dies_is_one_oserror_in_the_parent(tmp_path: Path) -> None:
    frames = [f for f in PATROL.frames() if isinstance(f, PoseFrame)]
    bg = BackgroundRecorders.spawn().open(tmp_path, "run", PATROL.buildings, PATROL.n_task, PATROL.n_relay)
    os.kill(bg._child.proc.pid, signal.SIGKILL)
    bg._child.proc.wait()
    with pytest.raises(ChildGone, match=r"the recorder process ended \(exit code -9\)"):
        for f in frames:
            bg.log_poses(f)
    with pytest.raises(OSError):
        bg.close()
    bg.close()  # idempotent


def test_sigterm_to_the_recorder_process_finishes_its_files(tmp_path: Path) -> None:
    bg = BackgroundRecorders.spawn().open(tmp_path, "run", PATROL.buildings, PATROL.n_task, PATROL.n_relay)
    _log(bg, list(PATROL.frames()))
    bg._child.proc.send_signal(signal.SIGTERM)
    assert bg._child.proc.wait(60) == 143
    assert readback.verify_rrd(tmp_path / "run.rrd")
    with open(tmp_path / "run.mcap", "rb") as f:  # finished, with the frames the child had taken
        assert make_reader(f).get_summary().statistics.message_count > 0
    with pytest.raises(OSError):
        bg.close()


class _Thread:
    """A `subprocess.Popen` stand-in for `serve` running in a thread of the test."""

    def __init__(self, target: threading.Thread) -> None:
        self.t, self.pid = target, os.getpid()

    def poll(self) -> int | None:
        return None if self.t.is_alive() else 0

    def wait(self, timeout: float | None = None) -> int:
        self.t.join(timeout)
        return 0


def test_a_write_failure_in_the_child_is_raised_once_in_the_parent_and_close_still_ends(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    class DiskFull:
        paths = {"mcap": tmp_path / "run.mcap"}
        closed = 0

        def log_poses(self, frame: PoseFrame) -> None:
            raise OSError(f"cannot write {tmp_path / 'run.mcap'}: No space left on device")

        def close(self) -> None:
            DiskFull.closed += 1

    monkeypatch.setattr("sim.recorders.open_recorders", lambda *a, **k: DiskFull())
    to_child_recv, to_child_send = Pipe(duplex=False)
    to_parent_recv, to_parent_send = Pipe(duplex=False)
    t = threading.Thread(target=background.serve, args=(to_child_recv, to_parent_send), daemon=True)
    t.start()
    child = Child(_Thread(t), to_child_send, to_parent_recv, "recorder")
    bg = BackgroundRecorders(child).open(tmp_path, "run", PATROL.buildings, 3, 3)
    poses = [f for f in PATROL.frames() if isinstance(f, PoseFrame)]
    with pytest.raises(OSError, match="No space left on device"):
        for f in poses:
            bg.log_poses(f)
            t.join(0.01)  # let the thread answer
    bg.log_poses(poses[0])  # reported once; the frames that follow are dropped without a second error
    bg.close()
    assert DiskFull.closed == 1 and not t.is_alive()


def test_a_packed_pose_frame_comes_back_exactly() -> None:
    rng = np.random.default_rng(3)
    f = PoseFrame(t=1.25, task_xy=rng.normal(size=(4, 2)), task_yaw=rng.normal(size=4), relay_xy=rng.normal(size=(3, 2)),
                  relay_yaw=rng.normal(size=3), relay_active=np.array([True, False, True]), lambda2=0.0123,
                  feasible=False, power_dbm=12.0)
    g = PoseFrame.unpacked(*f.packed())
    for name in ("task_xy", "task_yaw", "relay_xy", "relay_yaw", "relay_active"):
        a, b = getattr(f, name), getattr(g, name)
        assert a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b), name
    assert (g.t, g.lambda2, g.feasible, g.power_dbm) == (f.t, f.lambda2, f.feasible, f.power_dbm)
    empty = PoseFrame(t=0.0, task_xy=np.zeros((0, 2)), task_yaw=np.zeros(0), relay_xy=np.zeros((2, 2)),
                      relay_yaw=np.zeros(2), relay_active=np.ones(2, bool))
    assert PoseFrame.unpacked(*empty.packed()).task_xy.shape == (0, 2)
