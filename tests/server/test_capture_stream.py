"""A station capture processed while it is captured (``server.capture_stream``): the worker follows the frames.

The status protocol itself on small files (no processes), then the job runner with a real worker process
on the simulated 32 px station: a part is processed from the frames as they landed (same result as from its
stored capture), and a capture that fails midway ends its worker without touching the part's record.
"""

from __future__ import annotations

import errno
import io
import shutil
import threading
import time
from concurrent.futures import Future

import numpy as np
import pytest

from drivers.lights.simulated import FaultPlan
from server.archive import RAW_FRAMES, raw_buffer
from server import capture_stream
from server.capture_stream import CaptureAbandoned, CaptureStream, follow, write_status
from server.workers import WorkerPool, process_job
from tests.server._runners import wait_for
from tests.server.test_job_runner import Station

OPTIONS = {"methods": ["l2"], "foil": True, "foil_method": "stack", "depth": True, "gif": False, "outputs": None,
           "params": {}}


def _capture(folder, k=3, shape=(4, 5)):
    buf = raw_buffer(folder, (k, *shape))
    buf[:] = np.arange(k, dtype=np.float32)[:, None, None]
    write_status(folder, "0")
    return buf


def test_follow_adds_the_frames_that_landed_then_waits_for_go(tmp_path):
    job = tmp_path / "job"
    _capture(job / "raw.tmp")
    write_status(job / "raw.tmp", "1")
    got = []

    def add(frame):
        got.append(float(frame[0, 0]))
        if len(got) == 1:  # the capture goes on meanwhile: two more frames, then the hand-off
            write_status(job / "raw.tmp", "3")
            (job / "raw.tmp").rename(job / "raw")
            write_status(job / "raw", "go")

    frames = follow(job, add, timeout_s=5)
    assert got == [0.0, 1.0, 2.0] and frames.shape == (3, 4, 5) and float(frames[2, 0, 0]) == 2.0


@pytest.mark.parametrize("end", ["abandoned", "removed", "replaced", "silent"])
def test_follow_ends_on_an_abandoned_capture(tmp_path, end):
    job = tmp_path / "job"
    _capture(job / "raw.tmp")
    write_status(job / "raw.tmp", "1")
    if end == "abandoned":
        write_status(job / "raw.tmp", "abandoned")
    elif end == "removed":  # a failed capture: raw.tmp/ removed, no raw/
        shutil.rmtree(job / "raw.tmp")
    elif end == "replaced":  # stored anew after the capture (a flat field): handed over, not the frames followed
        def store_anew(frame):
            if (job / "raw").exists():
                return
            (job / "raw.tmp").rename(job / "raw")
            (job / "raw" / RAW_FRAMES).unlink()
            np.save(job / "raw" / RAW_FRAMES, np.zeros((3, 4, 5), np.float32))
            write_status(job / "raw", "go")

        assert follow(job, store_anew, timeout_s=5) is None
        return
    with pytest.raises(CaptureAbandoned):
        follow(job, lambda f: None, timeout_s=0.2)


def test_a_stream_abandoned_on_a_full_disk_ends_its_worker_at_once(tmp_path, monkeypatch):
    """No space for the ``abandoned`` status: the status file is removed instead (which reads as
    abandoned), so the worker lets go of the mapped frames now, not at its timeout (CI: a deleted
    part's frames then held the full disk's space for a minute)."""
    job = tmp_path / "job"
    _capture(job / "raw.tmp")
    stream = CaptureStream(lambda shape: Future(), job / "raw.tmp")
    stream.start((3, 4, 5))
    stream.landed(1)

    def full(folder, text):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(capture_stream, "write_status", full)  # the disk is full from here on
    stream.abandon(job / "raw")
    with pytest.raises(CaptureAbandoned, match="not handed over"):  # not "no frame and no hand-off for 60 s"
        follow(job, lambda f: None, timeout_s=60)


def test_a_status_that_cannot_be_written_leaves_no_temporary_file(tmp_path, monkeypatch):
    folder = tmp_path / "raw.tmp"
    folder.mkdir()
    monkeypatch.setattr(capture_stream.os, "replace", lambda a, b: (_ for _ in ()).throw(OSError(errno.ENOSPC, "full")))
    with pytest.raises(OSError):
        write_status(folder, "3")
    assert list(folder.iterdir()) == []


class _Pool(WorkerPool):
    """The real local pool, recording when each capture's worker was submitted."""

    gate = threading.Event()

    def __init__(self):
        super().__init__(1)
        self.followed: list[tuple[float, object]] = []

    def submit_capture(self, *args, **kwargs):
        fut = super().submit_capture(*args, **kwargs)
        self.followed.append((time.time(), fut))
        return fut


def _inspect(st, part):
    return st.jobs.submit_inspection(part_id=part, options=OPTIONS, profile=st.prof.name)[0]


def test_a_capture_is_processed_from_its_frames_as_they_land(tmp_path):
    with Station(tmp_path, pool=_Pool()) as st:
        # a capture that fails midway (the light board unplugged a few frames in) ends its worker
        board = st.board.board
        board.faults = FaultPlan(unplug_after=board.lines_seen + 40)  # dark, ambient (24 lines), a few lights
        failed = st.wait(_inspect(st, "unplugged").id)
        assert failed.state == "failed" and failed.error.startswith("capture failed")
        (t_sub, fut), = st.pool.followed
        with pytest.raises(CaptureAbandoned):
            fut.result(30)
        assert not (st.store.job_dir(failed.id) / "out").exists()
        assert not (st.store.job_dir(failed.id) / "raw.tmp").exists()
        board.faults = FaultPlan()
        board.replug()
        wait_for(lambda: st.rig.state == "idle", what="the rig reopened")
        # the next part: followed from its first frame, processed from the sums, as from its stored frames
        job = st.wait(_inspect(st, "good").id)
        assert job.state == "done", job.error
        t_sub, fut = st.pool.followed[-1]
        assert t_sub < job.capture_ended and fut.done()
        report = fut.result()["report"]
        assert report["stats"]["l2"]["streamed"] and report["timings"]["feed"] > 0
        replay = tmp_path / "replay"
        shutil.copytree(st.store.raw_dir(job.id), replay / "raw")
        again = process_job(str(replay), OPTIONS)["report"]
        assert "streamed" not in again["stats"]["l2"]
        for key in ("valid_pixels", "slope_deg_mean", "depth_range"):
            assert report["stats"]["l2"][key] == pytest.approx(again["stats"]["l2"][key], rel=1e-4)
        assert report["foil"]["misalignment"] == pytest.approx(again["foil"]["misalignment"], abs=1e-4)
        assert report["foil"]["area_px"] == again["foil"]["area_px"]
        normals = [np.load(io.BytesIO((d / "normal-l2.npy").read_bytes()))
                   for d in (st.store.out_dir(job.id), replay / "out")]
        np.testing.assert_allclose(normals[0], normals[1], atol=1e-5)
