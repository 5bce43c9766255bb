"""Worker processes never outlive the daemon, and never share a job folder with a stale writer."""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from server.workers import JobFolderBusy, WorkerPool, _submit_in_background, process_job

POOL_OWNER = textwrap.dedent("""
    import os, sys, time
    from server.workers import WorkerPool
    pool = WorkerPool(2)
    pids = sorted({pool._pool.submit(os.getpid).result(60) for _ in range(8)})
    print(" ".join(map(str, pids)), flush=True)
    time.sleep(600)
""")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.timeout(120)
def test_workers_exit_when_only_the_main_process_is_killed():
    proc = subprocess.Popen([sys.executable, "-c", POOL_OWNER], stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        workers = [int(p) for p in proc.stdout.readline().split()]
        assert workers and all(_alive(p) for p in workers)
        os.kill(proc.pid, signal.SIGKILL)  # the main process only, not its group
        proc.wait(10)
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [p for p in workers if _alive(p)], "worker processes survived their daemon"
    finally:
        if proc.poll() is None:
            proc.kill()
        os.killpg(proc.pid, signal.SIGKILL) if _group_alive(proc.pid) else None


PRELOAD_OWNER = textwrap.dedent("""
    import os, subprocess, sys, time
    code = "import sys, time, server.fork_preload; open(sys.argv[1], 'w').close(); time.sleep(600)"
    child = subprocess.Popen([sys.executable, "-c", code, sys.argv[1]],
                             env={**os.environ, "RELIEF_FORK_PARENT": str(os.getpid())})
    print(child.pid, flush=True)
    time.sleep(600)
""")


@pytest.mark.timeout(120)
def test_a_fork_server_orphaned_during_its_preload_exits_at_once(tmp_path):
    """A daemon killed while its fork server still imports the pipeline and loads the kernels (seconds; minutes
    when they compile) leaves no orphan working on: the preload watches its parent."""
    done = tmp_path / "preloaded"
    proc = subprocess.Popen([sys.executable, "-c", PRELOAD_OWNER, str(done)], stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        child = int(proc.stdout.readline())
        time.sleep(0.2)  # the child may not have reached its preload yet: it is named its parent all the same
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 5
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not done.exists(), "the preload finished before its parent was killed: the test proves nothing"
        assert not _alive(child), "the preloading process outlived its parent"
    finally:
        os.killpg(proc.pid, signal.SIGKILL) if _group_alive(proc.pid) else None


@pytest.mark.timeout(900)
def test_workers_inherit_the_warmed_kernels_and_the_daemon_never_imports_numba():
    """The fork server runs the solvers' kernel warm-up (server.warm_kernels, from server.fork_preload) before it
    forks a worker, so a
    worker has it done; the daemon's own process imports neither that module nor numba. (900 s: on a fresh
    install the warm-up compiles the kernels; later it loads numba's cache.)"""
    code = "import sys, server.app; print('numba' in sys.modules, 'server.warm_kernels' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["False", "False"], out.stderr
    pool = WorkerPool(1)
    try:
        warmed = "__import__('sys').modules['server.warm_kernels'].SECONDS is not None"
        assert pool._pool.submit(eval, warmed).result(900) is True
    finally:
        pool.close()


def test_a_pool_being_closed_starts_nothing_more():
    """A hand-over after close() fails at once instead of starting a fork server for a pool that is gone
    (a daemon stopped during its start waited seconds for one to import the pipeline)."""
    pool = WorkerPool(1)
    pool.close()
    with pytest.raises(RuntimeError, match="closing"):
        _submit_in_background(pool._pool, pool._closing, os.getpid).result(10)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


def test_a_second_writer_waits_for_the_first_then_gives_up(tmp_path):
    job = tmp_path / "job"
    job.mkdir()
    fd = os.open(job / ".writer", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)  # a stale worker still writing this folder
    try:
        with pytest.raises(JobFolderBusy, match="another process is still writing"):
            process_job(str(job), {}, writer_wait_s=0.3)
        assert not (job / "out").exists() and not (job / "out.tmp").exists()
    finally:
        os.close(fd)


def test_the_second_writer_proceeds_once_the_stale_one_is_gone(tmp_path):
    from algorithms.render import lambertian_sphere
    from algorithms.stack import save_stack

    job = tmp_path / "job"
    save_stack(lambertian_sphere(48).stack, job / "frames")
    fd = os.open(job / ".writer", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    threading.Timer(0.5, os.close, (fd,)).start()  # the stale writer dies
    res = process_job(str(job), {"methods": ["l2"]}, writer_wait_s=30)
    assert (job / "out" / "report.json").exists()
    assert any(a["name"] == "report.json" for a in res["artifacts"])


def test_prewarm_prepares_the_inverse_the_station_captures_use(tmp_path, monkeypatch):
    """The daemon's pre-warm asks for the rig's lights at the imager's frame size, and what a worker
    prepares from that is what the solve of a capture (its lights through ``raw/meta.json``) maps."""
    import json

    import numpy as np

    from algorithms.lights import light_model_from_dict
    from algorithms.normals import l2, solve
    from algorithms.stack import ImageStack
    from bench._daemon import small_profile
    from server import workers
    from server.job_runner import prewarm_solver
    from server.profiles import load_profile
    from server.station_factory import build_rig

    profile = load_profile(small_profile(tmp_path, size=(40, 30)))
    asked = []

    class Pool:
        def prewarm(self, lights, shape):
            asked.append((lights, shape))

    class Rig:
        calibration = None

    prewarm_solver(profile, None, Pool())
    assert asked == []  # no rig: analyses only, nothing to prepare
    prewarm_solver(profile, Rig(), Pool())
    ((lights, shape),) = asked
    assert shape == (30, 40)
    try:
        l2.keep_near_inverses(tmp_path / "cache")
        assert workers._prewarm(lights, shape)
        assert len(list((tmp_path / "cache").glob("near-inverse-*.npy"))) == 1
        l2.keep_near_inverses(tmp_path / "cache")  # another worker: nothing in memory
        monkeypatch.setattr(l2, "inv_sym3_planar", lambda *a, **k: pytest.fail("inverse computed, not mapped"))
        geometry = light_model_from_dict(json.loads(json.dumps(build_rig(profile).geometry.to_dict())))
        frames = np.random.default_rng(0).uniform(0.1, 1, (geometry.k, 30, 40)).astype(np.float32)
        assert solve(ImageStack(frames, geometry), "l2").stats["path"] == "near"
    finally:
        l2.keep_near_inverses(None)
