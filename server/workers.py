"""The worker pool: runs :func:`algorithms.pipeline.run` on stacks stored on disk.

Jobs travel as a folder path, not as arrays: the worker maps a station
capture's raw hand-off ``<job>/raw/frames.npy`` (:func:`server.archive.read_raw`:
no image decoding, no copy) or, for an upload, loads ``<job>/frames/`` with
:func:`algorithms.stack.load_stack`, runs the pipeline, writes every artifact
into ``<job>/out.tmp/`` and renames it to ``<job>/out/`` (so the output folder
is complete or absent), and returns a small summary (report + artifact list,
with the frames the capture's archive will hold: :func:`server.archive.archive_listing`).
Nothing big crosses the process boundary.

The pool is a local :class:`concurrent.futures.ProcessPoolExecutor` whose
processes come from multiprocessing's **fork server** (:func:`_context`): the
daemon has threads, so it never forks itself; the fork server is a fresh
single-threaded process, started once per daemon process, that imports the
pipeline once (:data:`PRELOAD`) and forks each worker from that state, so a
worker is ready in milliseconds instead of the ~2 s (1.5 CPU-s) a spawned
interpreter takes to import numpy, scipy and the solvers; a pool restarted after
a worker died, and every pool of a process after the first (the test suite's
daemons), costs no import at all. Workers never outlive the
daemon: each watches its parent (:func:`_watch_parent`) and exits within
:data:`PARENT_POLL_S` of the parent's death, even a ``kill -9`` of the main
process alone. A job folder has one writer at a time: :func:`process_job`
holds an exclusive ``flock`` on ``<job>/.writer`` while it writes, so a
restarted daemon's worker waits for a stale one (which is exiting) instead of
writing beside it. When the profile's
``station.scheduler`` names a Dask scheduler and ``distributed`` is
installed, the same function is submitted to that cluster instead; the
cluster's workers must see the data folder at the same path.

Stage progress: a local pool's workers put ``(job id, stage)`` on one
``multiprocessing`` queue as :func:`algorithms.pipeline.run` starts each of
its :data:`~algorithms.pipeline.STAGES`; a reader thread in the daemon hands
them to ``on_stage`` (the job runner publishes them as progress events).
Jobs on a Dask cluster report no stages.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import multiprocessing
import os
import shutil
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Callable

from server.archive import RAW_FRAMES, archive_listing, read_raw
from server.capture_stream import follow

__all__ = ["process_job", "process_capture", "WorkerPool", "BrokenProcessPool", "JobFolderBusy", "PARENT_POLL_S",
           "WRITER_WAIT_S"]

log = logging.getLogger("relief.workers")

#: Seconds between a worker's checks that the daemon that started it is alive.
PARENT_POLL_S = 0.25
#: Seconds a worker waits for another process to stop writing the same job folder.
WRITER_WAIT_S = 30.0


class JobFolderBusy(RuntimeError):
    """Another process kept writing the job folder for longer than :data:`WRITER_WAIT_S`."""


#: In a worker process: where :func:`_process` reports pipeline stages (set by :func:`_init_worker`).
_STAGES = None


def _init_worker(parent_pid: int, stages, cache_dir: str | None = None) -> None:
    """Worker initializer: watch the daemon (:func:`_watch_parent`), keep its stage queue and, with
    ``cache_dir``, share the solvers' kept matrices with the other workers through files there
    (:func:`algorithms.normals.l2.keep_near_inverses`)."""
    global _STAGES
    _STAGES = stages
    if cache_dir is not None:
        from algorithms.normals.l2 import keep_near_inverses

        keep_near_inverses(cache_dir)
    stages.cancel_join_thread()  # a worker's exit never waits for the daemon to read its last stage
    _watch_parent(parent_pid)


def _stage_reporter(job_id: str):
    """``progress(stage)`` for :func:`algorithms.pipeline.run`: puts ``(job_id, stage)`` on the stage queue."""
    queue = _STAGES
    if queue is None:  # a Dask worker, or called in-process
        return None
    return lambda stage: queue.put((job_id, stage))


def _report_early(job_id: str, report: dict, artifacts: list[dict]) -> None:
    """Put ``(job_id, "verdict", {"report", "artifacts"})`` on the stage queue (none: a Dask worker, in-process).

    The daemon judges the part from it at once (:meth:`server.job_runner.JobRunner.early`), while this
    worker still encodes and writes the views; ``artifacts`` lists them with ``bytes`` and ``etag`` None.
    """
    if _STAGES is not None:
        _STAGES.put((job_id, "verdict", {"report": report, "artifacts": artifacts}))


def _watch_parent(parent_pid: int) -> None:
    """Worker initializer: exit at once when the daemon process ``parent_pid`` is gone.

    A thread polls the parent's sentinel (:func:`multiprocessing.parent_process`: the read end
    of a pipe whose write end only the daemon holds, so it reads EOF once the daemon is dead,
    however it died). ``os.getppid()`` cannot tell: a worker's parent is the fork server
    (:func:`_context`), which stays up while any of its workers holds its "alive" pipe, i.e.
    until they exit; ``PR_SET_PDEATHSIG`` is not used because it fires when the parent *thread*
    that started the worker exits, and pool threads come and go. A process that multiprocessing
    did not start from ``parent_pid`` (no such parent recorded) polls ``os.getppid()`` instead.
    """
    parent = multiprocessing.parent_process()
    if parent is not None and parent.pid == parent_pid:
        def alive() -> bool:
            return parent.is_alive()
    else:
        def alive() -> bool:
            return os.getppid() == parent_pid

    def watch() -> None:
        while alive():
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    if not alive():
        os._exit(1)
    threading.Thread(target=watch, name="relief-parent-watch", daemon=True).start()


def _submit_in_background(pool: ProcessPoolExecutor, closing: threading.Event, fn, *args) -> Future:
    """``pool.submit(fn, *args)`` from a thread; the returned future follows the pool's.

    The first submit of a process starts its fork server, which imports :data:`PRELOAD` before it
    forks the first worker (seconds): the daemon's start does not wait for it (with ``spawn`` the
    workers imported as much, beside the start). A pool shut down or broken meanwhile fails the future;
    so does ``closing`` set before the hand-over (no fork server is started for a pool being closed:
    a daemon stopped during its start then waited seconds for a new one to import :data:`PRELOAD`).
    """
    out: Future = Future()

    def hand_over() -> None:
        if closing.is_set():
            out.set_exception(RuntimeError("the worker pool is closing"))
            return
        try:
            inner = pool.submit(fn, *args)
        except (BrokenProcessPool, RuntimeError, EOFError, OSError) as exc:
            # RuntimeError: the pool was shut down meanwhile; EOFError / OSError: the fork server died
            # under the submit (the daemon's process group was signalled to stop)
            out.set_exception(exc)
            return
        inner.add_done_callback(lambda f: out.cancel() if f.cancelled() else (
            out.set_exception(f.exception()) if f.exception() is not None else out.set_result(f.result())))

    threading.Thread(target=hand_over, name="relief-pool-start", daemon=True).start()
    return out


#: Modules the fork server imports once, before it forks the workers (:mod:`server.fork_preload`: the
#: pipeline (numpy, scipy, OpenCV, the solvers) and the compiled kernels, loaded or compiled once and inherited
#: by every worker, while it watches for the daemon's death; ``__main__``: the daemon's own script, which each
#: worker would otherwise import again)
PRELOAD = ["server.fork_preload", "__main__"]


def _context():
    """The multiprocessing context of the local pool: the fork server, preloaded with :data:`PRELOAD`.

    One fork server serves every pool of the process (it is started by the first); ``spawn``
    where the platform has no fork server.
    """
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    os.environ["RELIEF_FORK_PARENT"] = str(os.getpid())  # server.fork_preload.PARENT_ENV: whom it watches
    ctx.set_forkserver_preload(PRELOAD)
    return ctx


@contextlib.contextmanager
def _sole_writer(job: Path, wait_s: float):
    """Hold the exclusive lock of ``job``'s folder; released when the process dies too."""
    fd = os.open(job / ".writer", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise JobFolderBusy(f"{job.name}: another process is still writing this job's folder "
                                        f"after {wait_s:g} s") from None
                time.sleep(0.05)
        yield
    finally:
        os.close(fd)


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def process_job(job_dir: str, options: dict, *, writer_wait_s: float = WRITER_WAIT_S) -> dict:
    """Process one stored stack (runs in a worker process).

    Parameters
    ----------
    job_dir : str
        The job folder; its ``frames/`` holds the stack.
    options : dict
        Keyword arguments of :class:`algorithms.pipeline.Options`.
    writer_wait_s : float
        Seconds to wait for another process writing the same folder.

    Returns
    -------
    dict
        ``report`` (the pipeline report, plus ``simulated_part`` (a simulated line's part truth, when the
        stack's ``meta.json`` has it) and ``calibration``: the station
        calibration versions applied to the capture, when the stack's
        ``meta.json`` names them; ``frames_from``: ``"raw"`` when the stack was
        mapped from ``raw/``, ``"files"`` when decoded from ``frames/``;
        ``timings.write``: seconds writing the artifacts), ``artifacts``
        (list of ``name``, ``media_type``, ``bytes``, ``etag``) and
        ``process_s`` (seconds spent in this function).

    Raises
    ------
    algorithms.errors.ReliefError, ValueError
        The stack or the options are unusable (the job fails with the message).
    JobFolderBusy
        Another process kept writing the folder for ``writer_wait_s``.
    """
    job = Path(job_dir)
    with _sole_writer(job, writer_wait_s):
        return _process(job, options)


def process_capture(job_dir: str, options: dict, lights: dict, shape: tuple[int, ...], *, timeout_s: float,
                    writer_wait_s: float = WRITER_WAIT_S) -> dict:
    """:func:`process_job` of a station capture that is still being captured (runs in a worker process).

    The worker follows the capture's frames as they land (:func:`server.capture_stream.follow`) and
    adds each to an :class:`algorithms.pipeline.StackFeed` of ``options`` for ``lights``; once the
    job runner hands the stored capture over (``go``), the pipeline runs on ``raw/`` with that feed:
    what the feed summed is not computed again. The feed is not used when the stored frames or
    lights are not the ones followed (a calibration applied after the capture).

    Parameters
    ----------
    job_dir : str
        The job folder; its ``raw.tmp/frames.npy`` is being captured.
    options : dict
        Keyword arguments of :class:`algorithms.pipeline.Options`.
    lights : dict
        The light model the capture will carry (``to_dict()``).
    shape : (k, h, w)
        The stack's shape.
    timeout_s : float
        Longest wait for the next frame, or for the hand-off after the last one (s).
    writer_wait_s : float
        As :func:`process_job`.

    Returns
    -------
    dict
        As :func:`process_job`; ``report.timings.feed``: seconds spent adding the frames (during the capture).

    Raises
    ------
    server.capture_stream.CaptureAbandoned
        The capture was not handed over (failed, cancelled, not stored) or nothing came for ``timeout_s``.
    algorithms.errors.ReliefError, ValueError, JobFolderBusy
        As :func:`process_job`.
    """
    from algorithms.lights import light_model_from_dict
    from algorithms.pipeline import Options, StackFeed

    job = Path(job_dir)
    with _sole_writer(job, writer_wait_s):
        feed = StackFeed(Options(**options), light_model_from_dict(lights), tuple(shape[1:]))
        frames = follow(job, feed.add, timeout_s)
        return _process(job, options, None if frames is None else feed, frames)


def _process(job: Path, options: dict, feed=None, frames=None) -> dict:
    """:func:`process_job` once the folder is this process's alone (``feed``: the frames summed as they landed;
    ``frames``: the mapping of ``raw/frames.npy`` they were read from)."""
    from algorithms.pipeline import Options, run
    from algorithms.stack import load_stack

    t0 = time.perf_counter()
    raw = job / "raw"
    mapped = (raw / RAW_FRAMES).is_file()
    stack = read_raw(raw, frames, feed is not None and feed.finite) if mapped else load_stack(job / "frames")
    t_load = time.perf_counter() - t0
    result = run(stack, Options(**options), timings={"load": t_load}, progress=_stage_reporter(job.name), feed=feed)
    result.report["frames_from"] = "raw" if mapped else "files"
    # the station's calibration of this capture (server.calibration); a simulated line's part truth
    result.report.update({key: stack.meta[key] for key in ("calibration", "simulated_part") if key in stack.meta})
    t_write = time.perf_counter()
    frames = archive_listing(job.name, stack.k, stack.shape) if mapped else _frame_listing(job / "frames")
    if mapped:  # a station capture: the verdict goes out before the views are encoded and written
        _report_early(job.name, result.report, [
            {"name": a.name, "media_type": a.media_type, "bytes": None, "etag": None}
            for a in result.artifacts.values()] + frames)
    del stack
    listing = _write_out(job, result)
    result.report.setdefault("timings", {})["write"] = time.perf_counter() - t_write
    return {"report": result.report, "artifacts": listing + frames, "process_s": time.perf_counter() - t0}


def _write_out(job: Path, result) -> list[dict]:
    """Write the artifacts into ``out.tmp/``, rename it to ``out/``; returns their listing."""
    if "report.json" in result.artifacts:  # the worker added to the pipeline's report
        result.artifacts["report.json"].data = json.dumps(result.report, indent=2).encode()
    tmp, out = job / "out.tmp", job / "out"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    listing = []
    for art in result.artifacts.values():
        _write_file(tmp / art.name, art.data)
        listing.append({"name": art.name, "media_type": art.media_type, "bytes": len(art.data),
                        "etag": hashlib.sha256(art.data).hexdigest()[:32]})
    shutil.rmtree(out, ignore_errors=True)
    os.replace(tmp, out)
    return listing


_FRAME_TYPES = {".png": "image/png", ".tif": "image/tiff"}


def _frame_listing(frames: Path) -> list[dict]:
    """The stack's frames as ``frames/NN.png`` (16-bit) or ``frames/NN.tif`` (float32) artifacts."""
    out = []
    for p in sorted(frames.iterdir()):
        if p.stem.isdigit() and p.suffix in _FRAME_TYPES:
            data = p.read_bytes()
            out.append({"name": f"frames/{p.name}", "media_type": _FRAME_TYPES[p.suffix], "bytes": len(data),
                        "etag": hashlib.sha256(data).hexdigest()[:32]})
    return out


def _warm() -> int:
    """Import the pipeline in a fresh worker so the first job does not pay for it."""
    import algorithms.pipeline  # noqa: F401

    return os.getpid()


def _prewarm(lights: dict, shape: tuple[int, int]) -> bool:
    """Prepare what the default solve of a ``shape`` capture under ``lights`` keeps between stacks (a
    worker process; :meth:`WorkerPool.prewarm`); False when there is nothing to prepare."""
    from algorithms.lights import light_model_from_dict
    from algorithms.normals.l2 import prepare_near_inverse

    return prepare_near_inverse(light_model_from_dict(lights), tuple(shape))


def _log_prewarm_error(fut: Future) -> None:
    if not fut.cancelled() and fut.exception() is not None:  # the first stack then computes it itself
        log.warning("preparing the solve failed: %s", fut.exception())


class WorkerPool:
    """Local process pool, or a Dask cluster when a scheduler address is given.

    Parameters
    ----------
    workers : int
        Local processes (ignored with ``scheduler``).
    scheduler : str, optional
        Dask scheduler address (``tcp://host:8786``); needs ``distributed``.
    connect_timeout_s : float
        How long to try reaching the scheduler.
    on_stage : callable, optional
        ``on_stage(job_id, stage)``, called on a reader thread as a local
        worker starts each pipeline stage of job ``job_id`` (the job folder's
        name); it must not block, and what it raises is logged.
    on_report : callable, optional
        ``on_report(job_id, summary)``, on the same thread, when a local
        worker has the report of a station capture (``raw/``) and starts
        writing its artifacts: ``summary`` is ``{"report", "artifacts"}``,
        the artifacts of ``out/`` with ``bytes`` and ``etag`` None (not yet
        written). The job's future still completes with the full result.
    cache_dir : path, optional
        Where a local pool's workers keep what they compute once per rig
        and frame size (the near-field solve's inverse normal matrices),
        as files every worker maps, and a restarted daemon's workers too
        (:func:`algorithms.normals.l2.keep_near_inverses`). None: each
        worker keeps its own in memory.

    Raises
    ------
    RuntimeError
        ``scheduler`` given but ``distributed`` is not installed.
    OSError
        The scheduler cannot be reached within ``connect_timeout_s``.
    """

    def __init__(self, workers: int, scheduler: str | None = None, *, connect_timeout_s: float = 10.0,
                 on_stage: Callable[[str, str], None] | None = None,
                 on_report: Callable[[str, dict], None] | None = None, cache_dir: str | os.PathLike | None = None):
        self.size = workers
        self.cache_dir = None if cache_dir is None else str(cache_dir)
        self.on_stage, self.on_report = on_stage, on_report
        self._stages = None
        self.scheduler = scheduler
        self._client = None
        self._pool: ProcessPoolExecutor | None = None
        self._closing = threading.Event()
        if scheduler:
            try:
                from distributed import Client
            except ImportError as exc:
                raise RuntimeError(
                    f"profile names Dask scheduler {scheduler!r} but 'distributed' is not installed "
                    "(pip install 'relief[dask]')"
                ) from exc
            self._client = Client(scheduler, timeout=connect_timeout_s)
            self.size = sum(self._client.nthreads().values()) or 1
        else:
            self._start_local()

    def _start_local(self) -> None:
        ctx = _context()
        self._end_stages()
        self._stages = ctx.Queue()  # a new one per pool: a worker killed mid-put may leave the old one locked
        threading.Thread(target=self._read_stages, args=(self._stages,), name="relief-stages", daemon=True).start()
        self._pool = ProcessPoolExecutor(self.size, mp_context=ctx, initializer=_init_worker,
                                         initargs=(os.getpid(), self._stages, self.cache_dir))
        for _ in range(self.size):
            _submit_in_background(self._pool, self._closing, _warm)

    def prewarm(self, lights: dict, shape: tuple[int, int]) -> Future | None:
        """Have a worker prepare the solve of ``shape`` (h, w) captures under ``lights`` (a light model's
        ``to_dict()``) before the first one arrives: with :attr:`cache_dir`, the other workers then map
        what it wrote instead of computing it on their first stack. The future's result is False when
        the lights need nothing prepared. None on a Dask cluster (its workers keep their own)."""
        if self._pool is None:
            return None
        fut = _submit_in_background(self._pool, self._closing, _prewarm, lights, tuple(shape))
        fut.add_done_callback(_log_prewarm_error)
        return fut

    def _read_stages(self, queue) -> None:
        """Hand ``(job id, stage)`` items to ``on_stage`` until the ``None`` that :meth:`_end_stages` puts."""
        while True:
            try:
                item = queue.get()
            except (EOFError, OSError):  # the queue was closed under us
                return
            except Exception:  # a half-written item from a killed worker
                log.exception("unreadable stage report")
                continue
            if item is None:
                return
            listener = self.on_stage if len(item) == 2 else self.on_report
            if listener is not None:
                try:
                    listener(item[0], item[-1])
                except Exception:
                    log.exception("stage listener failed on %r", item[:2])

    def _end_stages(self) -> None:
        if self._stages is not None:
            self._stages.put(None)
            self._stages = None

    @property
    def kind(self) -> str:
        return "dask" if self._client is not None else "local"

    def submit(self, job_dir: Path, options: dict) -> Future:
        """Queue one job; the future's result is :func:`process_job`'s dict.

        A pool broken by a killed worker is replaced, and the job retried once
        on the new pool.
        """
        if self._client is not None:
            return self._client.submit(process_job, str(job_dir), options, pure=False)
        try:
            return self._pool.submit(process_job, str(job_dir), options)
        except BrokenProcessPool:
            self.restart()
            return self._pool.submit(process_job, str(job_dir), options)

    def submit_capture(self, job_dir: Path, options: dict, lights: dict, shape: tuple[int, ...],
                       timeout_s: float) -> Future | None:
        """Queue :func:`process_capture` of a capture that has just started; None on a Dask cluster (its
        workers cannot follow a file being written here) or a broken pool (the job is submitted after
        its capture instead)."""
        if self._pool is None:
            return None
        try:
            return self._pool.submit(process_capture, str(job_dir), options, lights, tuple(shape), timeout_s=timeout_s)
        except BrokenProcessPool:
            return None

    def restart(self) -> None:
        """Replace a broken local pool."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._start_local()

    def alive(self) -> bool:
        """Whether jobs can be submitted (a local pool whose processes have not died)."""
        if self._client is not None:
            return self._client.status == "running"
        procs = getattr(self._pool, "_processes", None) or {}
        return not getattr(self._pool, "_broken", False) and all(p.is_alive() for p in procs.values())

    def close(self) -> None:
        """Stop at once: running jobs are abandoned (they stay ``processing``
        in the store and are reprocessed by the next start's recovery)."""
        self._closing.set()
        self._end_stages()
        if self._client is not None:
            self._client.close()
        if self._pool is not None:
            procs = list((getattr(self._pool, "_processes", None) or {}).values())
            self._pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                p.terminate()
            for p in procs:
                p.join(5)
