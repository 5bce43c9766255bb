"""Station frames: raw hand-off to the workers (no image decoding), archive after the verdict, recovery.

Three daemon paths: the job runner in-process with the real ``process_job``
(so a test can forbid image decoding and hold the archive), the live daemon
over HTTP (a frame asked for before its archive is written), and ``relief
serve`` killed with ``kill -9`` between capture and archive, then restarted.
"""

from __future__ import annotations

import io
import shutil
import signal
import sqlite3
import threading
import time

import httpx
import numpy as np
import pytest
import tifffile

import algorithms.stack
import server.archive
from algorithms.stack import load_stack
from bench._daemon import free_port, small_profile, start, stop, wait_final
from server.archive import RAW_FRAMES, Archiver, write_raw
from server.store import JobStore
from tests.server.test_job_runner import Station

TOKEN = "frames-test-token-0123"


def _no_decoding(*args, **kwargs):
    raise AssertionError("an image was decoded on the station path")


def test_frames_reach_the_worker_raw_and_are_archived_exactly_after_the_verdict(tmp_path, monkeypatch):
    gate = threading.Event()
    real_archive = server.archive.write_archive

    def held_archive(raw, dest):
        assert gate.wait(60)
        real_archive(raw, dest)

    monkeypatch.setattr(server.archive, "write_archive", held_archive)
    monkeypatch.setattr(algorithms.stack, "read_image", _no_decoding)
    monkeypatch.setattr(tifffile, "imread", _no_decoding)
    with Station(tmp_path) as st:
        job = st.wait(st.inspect("raw-1").id)
        assert job.state == "done", job.error
        report = (st.store.out_dir(job.id) / "report.json").read_text()
        assert '"frames_from": "raw"' in report
        raw = st.store.raw_dir(job.id) / RAW_FRAMES
        assert raw.is_file() and not st.store.frames_dir(job.id).exists()  # done before the archive
        captured = np.load(raw)
        assert captured.shape == (24, 32, 32) and captured.dtype == np.float32
        listed = [a for a in job.artifacts if a.name.startswith("frames/")]
        assert [a.name for a in listed] == [f"frames/{i:02d}.tif" for i in range(24)]
        assert all(a.media_type == "image/tiff" for a in listed)
        monkeypatch.undo()
        gate.set()
        assert st.jobs.archived(job.id, 60)
        frames = st.store.frames_dir(job.id)
        assert not st.store.raw_dir(job.id).exists()
        assert [(frames / a.name[7:]).stat().st_size for a in listed] == [a.bytes for a in listed]
        archived = load_stack(frames)
        assert np.array_equal(archived.frames, captured)  # lossless: the very values the workers solved
        assert archived.lights.k == 24 and archived.meta["inspection"] == job.id


def test_the_rig_captures_into_the_mapped_hand_off_and_nothing_is_copied_after(tmp_path, monkeypatch):
    """The job runner hands the rig ``raw.tmp/frames.npy`` mapped (``raw_buffer``): the capture's
    frames are written there as they arrive, so the hand-off writes no frames, only the meta data."""
    copies = []
    real_save = server.archive._save_npy
    monkeypatch.setattr(server.archive, "_save_npy", lambda path, arr: (copies.append(path.name), real_save(path, arr)))
    with Station(tmp_path) as st:
        job = st.wait(st.inspect("mapped-1").id)
        assert job.state == "done", job.error
        assert RAW_FRAMES not in copies
        raw_dir = st.store.raw_dir(job.id)
        captured = np.load(raw_dir / RAW_FRAMES)
        assert captured.shape == (24, 32, 32) and captured.dtype == np.float32 and captured.max() > 0
        assert not (st.store.job_dir(job.id) / "raw.tmp").exists()
        assert st.jobs.archived(job.id, 60)
        assert np.array_equal(load_stack(st.store.frames_dir(job.id)).frames, captured)


def test_write_raw_into_a_raw_buffer_keeps_the_frames_or_replaces_another_array(tmp_path):
    """``write_raw`` on a ``raw_buffer`` folder: the mapped frames stay as written; a stack whose frames are
    another array (a flat-fielded copy) replaces the file; a full disk shows at ``raw_buffer``, not as SIGBUS."""
    from algorithms.lights import NearFieldLights, ring_positions
    from algorithms.stack import ImageStack
    from server.archive import raw_buffer, read_raw

    lights = NearFieldLights(ring_positions(4, 50.0, 0.0), working_distance_mm=90.0, pixel_size_mm=0.5)
    rng = np.random.default_rng(0)
    for other in (False, True):
        folder = tmp_path / f"raw-{other}"
        buf = raw_buffer(folder, (4, 6, 7))
        buf[:] = rng.uniform(size=buf.shape)
        frames = buf * np.float32(0.5) if other else buf
        write_raw(ImageStack(frames, lights), folder, extra_meta={"inspection": "x"})
        back = read_raw(folder)
        assert np.array_equal(back.frames, frames) and back.meta["inspection"] == "x" and back.lights.k == 4
        del buf, back
    with pytest.raises(OSError):
        raw_buffer(tmp_path / "huge", (1 << 20, 1 << 20, 1 << 10))  # 4 PB: no such disk


def test_a_frame_asked_for_before_its_archive_waits_for_it(live):
    job = live.wait(live.client.post("/v1/inspections", json={"part_id": "early-frame"}).json()["id"])
    assert job["state"] == "done", job["error"]
    art = next(a for a in job["artifacts"] if a["name"] == "frames/07.tif")
    r = live.client.get(art["href"])  # whether or not the archive thread got to it yet
    assert r.status_code == 200 and int(r.headers["content-length"]) == art["bytes"] == len(r.content)
    frame = tifffile.imread(io.BytesIO(r.content))
    inputs = live.client.get(f"{job['links']['self']}/artifacts/report.json").json()["inputs"]
    assert frame.dtype == np.float32 and frame.shape == (inputs["height"], inputs["width"]) and 0 < frame.mean() < 1
    assert live.client.get(art["href"], headers={"If-None-Match": r.headers["etag"]}).status_code == 304


def test_recovery_archives_a_finished_job_whose_archive_was_cut_off(tmp_path):
    store = JobStore(tmp_path)
    try:
        from algorithms.render import carton

        stack = carton(24, rig="distant12", seed=2).stack
        ids = []
        for part in ("no-archive", "both"):
            job, _ = store.create(kind="inspection", part_id=part, options={})
            store.transition(job.id, ("queued",), "done")
            write_raw(stack, store.raw_dir(job.id), {"inspection": job.id})
            ids.append(job.id)
        server.archive.write_archive(store.raw_dir(ids[1]), store.frames_dir(ids[1]))
        (store.job_dir(ids[0]) / "frames.tmp").mkdir()  # an archive cut short
        rec = store.recover()
        assert rec["archive"] == ids and rec["reprocess"] == [] and rec["failed"] == []
        archiver = Archiver(store)
        for i in ids:
            archiver.submit(i)
        archiver.stop()
        for i in ids:
            assert not store.raw_dir(i).exists()
            assert np.array_equal(load_stack(store.frames_dir(i)).frames, stack.frames)
    finally:
        store.close()


def test_kill_9_between_capture_and_archive_reprocesses_from_raw_then_archives(tmp_path):
    profile = small_profile(tmp_path, size=64)
    data = tmp_path / "data"
    port = free_port()
    proc = start(profile, data, port, TOKEN, "--workers", "1")
    url = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30) as c:
            ids = [c.post("/v1/inspections", json={"part_id": f"kill-{i}"}).json()["id"] for i in range(3)]
            deadline = time.monotonic() + 120
            while not any(c.get(f"/v1/inspections/{i}").json()["state"] == "processing" for i in ids):
                assert time.monotonic() < deadline, "nothing reached processing"
                time.sleep(0.02)
    finally:
        stop(proc, signal.SIGKILL)
    with sqlite3.connect(data / "jobs.sqlite") as db:
        processing = [r[0] for r in db.execute("SELECT id FROM jobs WHERE state = 'processing'")]
    if not processing:
        pytest.fail("the kill came only after processing had finished")
    kept = {}
    for i in processing:  # captured, not archived: the raw hand-off is all there is
        raw = data / "jobs" / i / "raw"
        assert (raw / RAW_FRAMES).is_file() and not (data / "jobs" / i / "frames").exists()
        kept[i] = np.load(raw / RAW_FRAMES)
        shutil.copy(raw / RAW_FRAMES, tmp_path / f"{i}.npy")
    proc = start(profile, data, port, TOKEN, "--workers", "1")
    try:
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30) as c:
            jobs = {j["id"]: j for j in wait_final(c, ids, 240)}
            for i, frames in kept.items():
                assert jobs[i]["state"] == "done", jobs[i]
                report = c.get(f"/v1/inspections/{i}/artifacts/report.json").json()
                assert report["frames_from"] == "raw"
                r = c.get(f"/v1/inspections/{i}/artifacts/frames/05.tif")  # waits for the archive
                assert r.status_code == 200 and np.array_equal(tifffile.imread(io.BytesIO(r.content)), frames[5])
    finally:
        stop(proc)
    for i, frames in kept.items():
        assert not (data / "jobs" / i / "raw").exists()
        assert np.array_equal(load_stack(data / "jobs" / i / "frames").frames, frames)
