"""Device faults during real inspections through the daemon: each part ends ``failed`` with a reason a
person understands, lights off, ``/readyz`` shows the fault, and the station recovers by itself.

Devices: the real serial light driver over the simulated board (cable pulled
mid-capture, garbled lines), the simulated camera (timeouts), the real
firmware in simavr behind a pseudo-terminal (board killed mid-capture and
powered again), the worker pool (a worker killed mid-job), and a small tmpfs
as the data folder (disk full while artifacts are written).
"""

from __future__ import annotations

import os
import signal
import shutil
import time
from pathlib import Path

import pytest

from bench._daemon import small_profile
from drivers.lights import simavr
from drivers.lights.simulated import FaultPlan, SimulatedDevice, SimulatedLightController
from server.station_factory import build_rig
from tests.server.conftest import LiveServer
from tests.system import require, small_disk


def _until(predicate, what: str, timeout: float = 60):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def _held(folder) -> int:
    """Bytes of ``folder``'s file system used by files no longer in it (deleted, still open or mapped)."""
    files = 0
    for f in folder.rglob("*"):
        try:
            files += f.stat().st_blocks * 512 if f.is_file() else 0
        except FileNotFoundError:  # removed while we walk
            pass
    return shutil.disk_usage(folder).used - files


def _holders(folder) -> list[str]:
    """``pid: what`` of every open file or mapping under ``folder`` (from /proc), to name a leak."""
    out = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            out += [f"{proc.name}: fd {os.readlink(fd)}" for fd in (proc / "fd").iterdir() if str(folder) in os.readlink(fd)]
            out += [f"{proc.name}: map {ln.split()[-1]}" for ln in (proc / "maps").read_text().splitlines() if str(folder) in ln]
        except OSError:  # gone, or not ours to read
            continue
    return sorted(set(out))


def _post(srv, part: str) -> str:
    r = srv.client.post("/v1/inspections", json={"part_id": part})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _board_server(tmp_path, board: SimulatedDevice, **kw) -> LiveServer:
    factory = lambda profile: build_rig(profile, lights=SimulatedLightController(sim=board))  # noqa: E731
    srv = LiveServer(tmp_path / "data", profile=str(small_profile(tmp_path, size=64)), workers=1,
                     rig_factory=factory, **kw)
    return srv


def _fast_polls(srv) -> None:
    srv.daemon.rig.poll_s = srv.daemon.rig.reopen_s = 0.1


def test_cable_pulled_mid_capture(tmp_path):
    board = SimulatedDevice()
    with _board_server(tmp_path, board) as srv:
        _fast_polls(srv)
        assert srv.wait(_post(srv, "before"))["state"] == "done"
        board.faults = FaultPlan(unplug_after=board.lines_seen + 6)  # a few lines into the next sequence
        job = srv.wait(_post(srv, "pulled"))
        assert job["state"] == "failed" and "capture failed" in job["error"], job
        assert "light" in job["error"].lower()
        _until(lambda: srv.anon.get("/readyz").status_code == 503, "readyz did not show the fault")
        ready = srv.anon.get("/readyz").json()
        assert "devices" in ready["detail"]
        _until(lambda: not any(board.firmware.applied()), "lights left on (the watchdog must switch them off)", 10)
        board.replug()
        _until(lambda: srv.anon.get("/readyz").status_code == 200, "the station did not recover by itself")
        assert srv.wait(_post(srv, "after"))["state"] == "done"


def test_garbled_serial_lines_are_retried(tmp_path):
    board = SimulatedDevice(faults=FaultPlan(garble=0.1, seed=3))
    with _board_server(tmp_path, board) as srv:
        job = srv.wait(_post(srv, "noisy-line"))
        assert job["state"] == "done" or ("light" in (job["error"] or "").lower()), job
        assert not any(board.firmware.applied())


def test_camera_timeout_fails_the_part_then_the_next_one_passes(tmp_path):
    board = SimulatedDevice()
    with _board_server(tmp_path, board) as srv:
        _fast_polls(srv)
        assert srv.wait(_post(srv, "warm"))["state"] == "done"
        srv.daemon.rig.call(lambda rig: rig.imager.inject("timeout", 10))
        job = srv.wait(_post(srv, "stalled-camera"))
        assert job["state"] == "failed" and "no frame within" in job["error"], job
        assert not any(board.firmware.applied())
        _until(lambda: srv.client.get("/v1/station").json()["state"] != "fault", "station stuck in fault")
        assert srv.wait(_post(srv, "camera-back"))["state"] == "done"


def test_worker_killed_mid_job_is_retried(tmp_path):
    board = SimulatedDevice()
    with _board_server(tmp_path, board) as srv:
        pool = srv.daemon.pool._pool
        job_id = _post(srv, "worker-dies")
        _until(lambda: srv.client.get(f"/v1/inspections/{job_id}").json()["state"] == "processing", "never processing")
        for p in list(pool._processes.values()):
            os.kill(p.pid, signal.SIGKILL)
        job = srv.wait(job_id)
        assert job["state"] == "done" or "worker process died" in job["error"], job
        assert srv.wait(_post(srv, "next"))["state"] == "done"
        assert srv.anon.get("/readyz").status_code == 200


@pytest.mark.timeout(300)
def test_firmware_board_killed_mid_capture_and_powered_again(tmp_path):
    require(simavr.missing_tools(), "gcc-avr avr-libc simavr libsimavr-dev libsimavrparts1 libelf-dev")
    link = tmp_path / "leds"
    sim = simavr.FirmwareSim(link).start()
    try:
        profile = small_profile(tmp_path, "ring24-simavr", size=64, lights_port=str(link))
        with LiveServer(tmp_path / "data", profile=str(profile), workers=1) as srv:
            _fast_polls(srv)
            assert srv.wait(_post(srv, "fw-before"))["state"] == "done"
            assert simavr.FirmwareSim.levels(sim.wait_for(lambda s: not any(simavr.FirmwareSim.levels(s)))) \
                == [0] * 28
            job_id = _post(srv, "fw-killed")
            _until(lambda: srv.client.get(f"/v1/inspections/{job_id}").json()["state"] == "capturing", "no capture")
            sim.kill()
            job = srv.wait(job_id)
            assert job["state"] == "failed" and "capture failed" in job["error"], job
            _until(lambda: srv.anon.get("/readyz").status_code == 503, "readyz did not show the fault")
            sim = simavr.FirmwareSim(link).start()  # the board is powered again, same port
            _until(lambda: srv.anon.get("/readyz").status_code == 200, "no recovery after power-up", 90)
            assert srv.wait(_post(srv, "fw-after"))["state"] == "done"
            sim.wait_for(lambda s: not any(simavr.FirmwareSim.levels(s)))
    finally:
        sim.stop()


@pytest.mark.timeout(300)
def test_disk_full_while_writing_artifacts(tmp_path):
    with small_disk(tmp_path / "small", "3m") as data:
        board = SimulatedDevice()
        factory = lambda profile: build_rig(profile, lights=SimulatedLightController(sim=board))  # noqa: E731
        with LiveServer(data / "d", profile=str(small_profile(tmp_path, size=96)), workers=1,
                        rig_factory=factory) as srv:
            ids, failed = [], None
            before = shutil.disk_usage(data).used
            for i in range(40):
                ids.append(_post(srv, f"fill-{i}"))
                job = srv.wait(ids[-1])
                if job["state"] == "failed":
                    failed = job
                    break
                if i == 0:
                    # leave room for the job store's rows but not for another part's frames and artifacts, so
                    # the disk fills while a part is written (filling it part by part, the store's own write
                    # could be the one that finds it full: a 503 at the post, which the API tests cover)
                    part = shutil.disk_usage(data).used - before
                    (data / "filler").write_bytes(bytes(max(shutil.disk_usage(data).free - part // 2, 0)))
            assert failed is not None, "the 3 MB disk never filled"
            assert "space" in failed["error"].lower(), failed
            assert not any(board.firmware.applied())
            (data / "filler").unlink()
            for j in ids[:-1]:
                srv.client.delete(f"/v1/inspections/{j}")
            _until(lambda: srv.anon.get("/readyz").status_code == 200, "store not writable again")

            # a writer that still has the last parts' frames mapped (the archiver, a worker that followed a
            # capture) releases them once it finishes: within seconds, never left behind
            try:
                _until(lambda: _held(data) < 256 * 1024, "deleted inspections still hold space (a mapped raw/frames.npy?)",
                       timeout=30)
            except AssertionError as exc:
                raise AssertionError(f"{exc}; open or mapped under the data folder: {_holders(data)}") from None
            assert srv.wait(_post(srv, "after-cleanup"))["state"] == "done"
