"""The job runner: queue -> capture request -> worker pool -> verdict -> store -> retention -> events.

Lifecycle of an inspection here::

    queued --(capture thread: RigRunner.capture)--> capturing
           --(raw frames saved atomically)-------> processing  (submitted to the pool;
                                                                the thread moves on)
           --(worker's early report: verdict)----> done  (views still being written)
           --(pool callback: views written)-----> done, artifacts complete
           --(Archiver thread)-------------------> frames/ archived, raw/ removed

Verdict first: a local worker processing a station capture sends its
report on the stage queue as soon as the verdict's inputs exist
(:meth:`JobRunner.early`), and the part is ``done`` then, with every
artifact listed (the views with ``bytes`` null: not written yet). The
worker meanwhile encodes and writes the views; when its future completes
(:meth:`JobRunner._processed`) the listing gets the sizes and ETags, the
``inspection`` event is published once more (same ``done`` state) and the
frames are archived. A request for a view before that waits for it
(:meth:`JobRunner.written`). Analyses and Dask jobs are ``done`` when
their future completes, as before.

The capture reaches the workers as raw float32 (``raw/frames.npy``,
:mod:`server.archive`: no image encoding before the verdict, no decoding in
the worker); its lossless archive ``frames/NN.tif`` is written after the
verdict by :attr:`JobRunner.archiver`, and a request for a frame before
that waits for it (:meth:`JobRunner.archived`).

An analysis (an uploaded stack, :meth:`JobRunner.submit_analysis`) enters
at ``processing``; a job runner built without a rig runs analyses only.

Pipelining: the capture thread asks the rig for part N+1 as soon as part N's
frames are stored, while the pool processes N (``pipelined=False`` waits
for N's result first).

Events: every job state change is published as an
:class:`~server.events.InspectionEvent` (built here, and only here), every
change of the combined station state as a
:class:`~server.events.StationEvent`, and the progress of each part in
flight as a :class:`~server.events.ProgressEvent` (``capture`` after every
step of the light sequence, from the rig thread; ``processing`` when it is
submitted to the pool, then with ``step`` at each pipeline stage the worker
reports through the pool's stage queue (:meth:`JobRunner.stage`);
``done``/``failed`` from the pool callback: worker processes cannot publish). :attr:`JobRunner.in_flight` holds the latest
progress of every part still in flight, for the server-rendered page. In-process consumers hook in with
``broker.listen`` (see :mod:`server.events`).

Station states (rig state first, then the pool): ``fault``,
``calibrating``, ``capturing``, ``processing`` (rig idle, pool busy), ``idle``.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import threading
import time
from concurrent.futures import Future
from dataclasses import replace

import numpy as np

from server.archive import RAW_FRAMES, Archiver, raw_buffer, write_raw
from server.capture_stream import CaptureStream
from server.early import EarlyVerdicts, UnknownRecipe, judge
from server.events import EventBroker, InspectionDeleted, InspectionEvent, ProgressEvent, StationEvent
from server.job import Job
from server.metrics import Metrics
from server.rig_runner import CaptureRequest, RigRunner, StationBusy
from server.store import JobStore, StoreError
from server.workers import BrokenProcessPool, WorkerPool

#: Capture cycle (s) assumed for ``Retry-After`` until one has been measured.
DEFAULT_CYCLE_S = 2.0

__all__ = ["JobRunner", "save_raw", "prewarm_solver"]

log = logging.getLogger("relief.jobs")


def save_raw(store: JobStore, job: Job, stack) -> None:
    """Write ``job``'s ``raw/`` atomically (``raw.tmp`` + rename): the raw float32 hand-off to the
    workers (:func:`server.archive.write_raw`; archived losslessly after the verdict). When the rig
    captured into ``raw.tmp/frames.npy`` (:func:`raw_tmp_buffer`), only the meta data is left to write."""
    tmp = store.job_dir(job.id) / "raw.tmp"
    try:
        if not (tmp / RAW_FRAMES).is_file():
            shutil.rmtree(tmp, ignore_errors=True)
        write_raw(stack, tmp, extra_meta={"part_id": job.part_id, "inspection": job.id})
        os.replace(tmp, store.raw_dir(job.id))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def raw_tmp_buffer(store: JobStore, job: Job, stream: CaptureStream | None = None):
    """``stack_buffer`` of ``job``'s capture (:class:`server.rig_runner.CaptureRequest`): the rig writes the
    frames into a fresh ``raw.tmp/frames.npy`` mapping (:func:`server.archive.raw_buffer`), which
    :func:`save_raw` then renames to ``raw/`` without copying them. With ``stream``, the worker that
    follows the frames is started as soon as that file exists (:meth:`CaptureStream.start`)."""
    tmp = store.job_dir(job.id) / "raw.tmp"

    def make(shape: tuple[int, ...]):
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            buf = raw_buffer(tmp, shape)
        except OSError:  # no room for it (a full disk): capture into memory, and let save_raw fail the part
            shutil.rmtree(tmp, ignore_errors=True)
            return np.empty(shape, np.float32)
        if stream is not None:
            stream.start(shape)
        return buf

    return make


def _smoothed(previous: float | None, value: float, weight: float = 0.2) -> float:
    """Exponential moving average: ``value`` given ``weight`` against ``previous`` (``value`` when none)."""
    return value if previous is None else (1.0 - weight) * previous + weight * value


def capture_raw(rig: RigRunner, store: JobStore, job: Job, request: CaptureRequest,
                stream: CaptureStream | None = None) -> float | None:
    """Capture ``job`` into its mapped ``raw.tmp/`` (:func:`raw_tmp_buffer`) and hand it off as ``raw/``
    (:func:`save_raw`) unless cancelled meanwhile; returns the time the capture ended, None when nothing
    was captured. The daemon keeps no copy of the stack (the workers map ``raw/frames.npy``), and a
    ``raw.tmp/`` that was not handed off (cancelled, failed) is removed. With ``stream``, a worker
    follows the frames as they land (:class:`server.capture_stream.CaptureStream`).

    Raises what :meth:`RigRunner.capture`'s future or :func:`save_raw` raise.
    """
    landed = None if stream is None else stream.landed
    try:
        stack = rig.capture(replace(request, stack_buffer=raw_tmp_buffer(store, job, stream), landed=landed)).result()
        t_captured = time.time()
        if stack is not None and not request.cancel.is_set():
            save_raw(store, job, stack)
        return None if stack is None else t_captured
    finally:
        shutil.rmtree(store.job_dir(job.id) / "raw.tmp", ignore_errors=True)


def settle_unrecorded(runner: "JobRunner", job_id: str, exc: Exception) -> None:
    """After the store refused a state change of ``job_id`` mid-capture: retry every second until it takes one.

    A part left ``capturing`` fails (as :meth:`JobStore.recover` fails it: present it again), one left
    ``processing`` but not in the pool is submitted again; a ``queued`` one stays queued. The capture
    thread waits here: no part is captured while the store cannot record it.
    """
    log.error("inspection %s: the job store refused its state (%s); retrying every second", job_id, exc)
    while not runner._stop.is_set():
        try:
            job = runner.store.get(job_id)
            if job is not None and job.state == "capturing":
                runner._finish_failed(job_id, f"capture not recorded: {exc}; present the part again",
                                      state="capturing")
            elif job is not None and job.state == "processing" and job_id not in runner._inflight:
                runner.process(job)
            return
        except StoreError:
            runner._stop.wait(1.0)


def capture_lights(profile, rig: RigRunner):
    """The light model the rig's captures carry: the profile's, or the calibration's when it has one."""
    lights = profile.geometry.light_model()
    return lights if rig.calibration is None else rig.calibration.light_model(lights)


def prewarm_solver(profile, rig: RigRunner | None, pool: WorkerPool) -> None:
    """Have the pool prepare the solve of this station's captures (:meth:`WorkerPool.prewarm`): the rig's
    lights (the calibration's, when it has any) at the imager's frame size (its ROI's, when set). Nothing
    without a rig or a known frame size (a real camera reports its own)."""
    size = profile.imager.size if profile.imager.roi is None else profile.imager.roi[2:]
    if rig is None or size is None:
        return
    pool.prewarm(capture_lights(profile, rig).to_dict(), (int(size[1]), int(size[0])))


#: seconds a following worker waits beyond the sequence's timeout for the next frame or the hand-off
STREAM_MARGIN_S = 30.0


def capture_stream(runner: "JobRunner", job: Job) -> CaptureStream | None:
    """The :class:`CaptureStream` of ``job``'s capture: a local pool's worker starts on it with the first
    frame. None when the frames stored will not be the frames captured (a flat field makes new ones)."""
    rig, submit = runner.rig, getattr(runner.pool, "submit_capture", None)
    if submit is None or (rig.calibration is not None and rig.calibration.flat is not None):
        return None
    lights = capture_lights(runner.profile, rig).to_dict()
    folder = runner.store.job_dir(job.id)
    timeout = runner.profile.sequence.timeout_s + STREAM_MARGIN_S
    return CaptureStream(lambda shape: submit(folder, job.pipeline_options, lights, shape, timeout), folder / "raw.tmp")


def submit_captured(runner: "JobRunner", job: Job, started: list[float], t_captured: float | None,
                    cancel: threading.Event, stream: CaptureStream | None) -> None:
    """``job``'s capture is stored (``t_captured``: its end; None: nothing captured): record it and submit it,
    to the worker that followed it with ``stream`` (the capture thread; ``started``: the capture's start)."""
    if t_captured is None or cancel.is_set():
        return
    t1 = time.time()  # capture_s: the rig's sequence; then raw/ (metrics.timings.handoff), then the pool
    runner._cycle_s = _smoothed(runner._cycle_s, t1 - started[0])
    runner._handoff_s[job.id] = t1 - t_captured
    upd = runner.store.transition(job.id, ("capturing",), "processing", capture_ended=t_captured)
    if upd is None:
        return
    runner.process(upd, stream)
    if not runner.pipelined:
        runner._wait_processed(job.id)


class JobRunner:
    """Runs jobs from the store to a verdict.

    Parameters
    ----------
    profile : server.profiles.StationProfile
        Its ``verdict`` rules judge every job.
    store, pool, broker, metrics
        The daemon's job store, worker pool, event broker and metrics.
    rig : RigRunner, optional
        Captures inspections; without it only analyses run.
    pipelined : bool
        Capture the next part while the previous one is processed.
    retention : int
        Finished jobs kept (oldest deleted first).
    """

    def __init__(self, profile, store: JobStore, pool: WorkerPool, broker: EventBroker, metrics: Metrics,
                 *, rig: RigRunner | None = None, pipelined: bool = True, retention: int = 500):
        self.profile, self.store, self.pool, self.broker, self.metrics = profile, store, pool, broker, metrics
        self.rig, self.pipelined, self.retention = rig, pipelined, retention
        self._capturing: tuple[str, threading.Event] | None = None
        self._inflight: dict[str, Future] = {}
        self._inflight_lock = threading.Lock()
        self._state_lock = threading.RLock()
        self._last_state: str | None = None
        self._cycle_s: float | None = None
        self._capture_t0: float | None = None
        self._progress: dict[str, ProgressEvent] = {}
        self._progress_lock = threading.Lock()
        self._handoff_s: dict[str, float] = {}  # seconds writing raw/, until the pool callback
        self.views = EarlyVerdicts(self)  # done at their early verdict, views being written (server.early)
        self._wake, self._stop = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, name="relief-jobs", daemon=True)
        self.archiver = Archiver(store)

    # -- state -----------------------------------------------------------
    @property
    def state(self) -> str:
        """The station state: the rig's unless it is idle, then ``processing`` or ``idle``."""
        rig = self.rig.state if self.rig is not None else "idle"
        if rig != "idle":
            return rig
        return "processing" if self._inflight else "idle"

    @property
    def inflight(self) -> int:
        """Jobs in the worker pool."""
        return len(self._inflight)

    @property
    def in_flight(self) -> list[ProgressEvent]:
        """The latest progress of each part being captured or processed, oldest part first."""
        return list(self._progress.values())

    def retry_after(self, queued: int) -> int:
        """Seconds until the next queued part leaves the queue and frees a slot (``Retry-After``).

        The queue drains one part per capture cycle (EWMA of the measured
        cycles, :data:`DEFAULT_CYCLE_S` before the first): what is left of the
        capture in progress, else one whole cycle; rounded up, at least 1 s.
        """
        cycle = self._cycle_s or DEFAULT_CYCLE_S
        started = self._capture_t0
        left = cycle - (time.time() - started) if started is not None else cycle
        return max(1, math.ceil(left if left > 0.05 else cycle))

    def publish_state(self) -> None:
        """Publish a ``station`` event if the station state changed since the last one."""
        with self._state_lock:  # held while publishing, so listeners see the changes in order
            state = self.state
            if state != self._last_state:
                self._last_state = state
                self.broker.publish(StationEvent(state, self.rig.fault_reason if self.rig is not None else None))

    # -- public ----------------------------------------------------------
    def start(self, reprocess: list[str] = (), archive: list[str] = ()) -> None:
        """Archive recovered finished jobs' raw frames, resubmit recovered ``processing`` jobs,
        then start capturing (if there is a rig).

        A finished job of ``archive`` whose views were never written (the
        daemon stopped after its early verdict) is given to the pool again
        first: its listing is completed, then its frames are archived.
        """
        for job_id in self.views.rewrite_lost(archive):
            self.archiver.submit(job_id)
        for job_id in reprocess:
            job = self.store.get(job_id)
            if job is not None:
                self.process(job)
        if self.rig is not None:
            self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        current = self._capturing
        if current is not None:
            current[1].set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        self.archiver.stop(timeout)

    def written(self, job_id: str, timeout: float = 60.0) -> bool:
        """Wait until the artifacts of ``job_id`` are written (``True`` at once when none are pending)."""
        return self.views.wait(job_id, timeout)

    def archived(self, job_id: str, timeout: float = 60.0) -> bool:
        """Wait until ``job_id``'s frames are archived (queued first if the pool callback has not yet);
        ``True`` at once when it has no raw frames."""
        if self.store.raw_dir(job_id).is_dir():
            self.archiver.submit(job_id)
        return self.archiver.wait(job_id, timeout)

    def submit_inspection(self, *, part_id: str, options: dict, profile: str | None, **create) -> tuple[Job, bool]:
        """Queue a capture of ``part_id``; returns ``(job, created)``.

        ``create`` are the other keywords of :meth:`JobStore.create`
        (``idem_key``, ``idem_hash``, ``max_queued``). New jobs are refused
        while the rig is faulted.

        Raises
        ------
        server.store.Refused, QueueFull, IdempotencyConflict, StoreError
            From :meth:`JobStore.create`.
        """
        rig = self.rig
        refuse = "this daemon has no rig" if rig is None else (
            f"station faulted: {rig.fault_reason}" if rig.state == "fault" else None)
        job, created = self.store.create(kind="inspection", part_id=part_id, options=options, profile=profile,
                                         retry_after=self.retry_after, refuse=refuse, **create)
        if created:
            self._wake.set()
            self.broker.publish(InspectionEvent(job))
        return job, created

    def submit_analysis(self, job_id: str, *, part_id: str, options: dict, profile: str | None) -> Job:
        """Process the stack already stored in ``store.frames_dir(job_id)``; returns the job (``processing``)."""
        job, _ = self.store.create(kind="analysis", part_id=part_id, options=options, profile=profile,
                                   state="processing", job_id=job_id)
        self.process(job)
        return self.store.get(job_id)

    def cancel(self, job_id: str) -> Job | None:
        """Cancel a queued, capturing or processing job; returns it, or ``None`` if already final."""
        now = time.time()
        job = self.store.transition(job_id, ("queued",), "cancelled", error="cancelled", finished_at=now)
        current = self._capturing
        if job is None and current is not None and current[0] == job_id:
            current[1].set()
            job = self.store.transition(job_id, ("capturing",), "cancelled", error="cancelled", finished_at=now)
        if job is None:
            job = self.store.transition(job_id, ("processing",), "cancelled", error="cancelled", finished_at=now)
            with self._inflight_lock:
                fut = self._inflight.pop(job_id, None)
            if fut is not None:
                fut.cancel()
        if job is not None:
            if self.store.raw_dir(job_id).is_dir():  # cancelled while processing: keep the capture
                self.archiver.submit(job_id)
            self.announce(job)
            self._publish_progress(job, "cancelled", 1, 1)
        return job

    def delete(self, job_id: str) -> bool:
        """Delete a finished job (row and folder); ``False`` if absent or still active."""
        if not self.store.delete(job_id):
            return False
        self.broker.publish(InspectionDeleted(job_id))
        return True

    def process(self, job: Job, stream: CaptureStream | None = None) -> None:
        """Submit a job whose frames are on disk to the pool (state ``processing``); with ``stream``, hand
        the capture over to the worker that followed it instead (:meth:`CaptureStream.go`)."""
        upd = self.store.transition(job.id, ("processing", "capturing", "queued"), "processing",
                                    process_started=time.time(), attempts=job.attempts + 1)
        if upd is None:
            return
        try:
            fut = None if stream is None else stream.go(self.store.raw_dir(job.id))
            fut = fut or self.pool.submit(self.store.job_dir(job.id), job.pipeline_options)
        except Exception as exc:  # pool cannot accept work at all
            self._finish_failed(job.id, f"worker pool unavailable: {exc}")
            return
        with self._inflight_lock:
            self._inflight[job.id] = fut
        self.announce(upd)
        self._publish_progress(upd, "processing", 0, 1)
        fut.add_done_callback(lambda f, j=job.id, r=job.recipe: self._processed(j, f, r))

    # -- capture thread --------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            job = None if self.rig.state == "fault" else self.store.next_queued("inspection")
            if job is None:
                self.publish_state()
                self._wake.wait(0.2 if self.rig.state == "fault" else 0.5)
                self._wake.clear()
                continue
            try:
                self._capture(job)
            except StoreError as exc:  # a full disk refused the part's next state: settle it once it can
                settle_unrecorded(self, job.id, exc)

    def _capture(self, job: Job) -> None:
        cancel = threading.Event()
        started: list[float] = []

        def on_start() -> bool:  # rig thread, right before the capture
            if cancel.is_set() or self._stop.is_set():  # stopping: the part stays queued for the next start
                return False
            started.append(time.time())
            self._capture_t0 = started[0]
            upd = self.store.transition(job.id, ("queued",), "capturing", capture_started=started[0])
            if upd is not None:
                self.announce(upd)
            return upd is not None

        def progress(done: int, total: int) -> None:  # rig thread, after every step
            if not cancel.is_set():
                self._publish_progress(job, "capture", done, total)

        self._capturing = (job.id, cancel)
        stream = capture_stream(self, job)  # a worker follows the frames as they land
        try:
            try:
                t_captured = capture_raw(self.rig, self.store, job, CaptureRequest(cancel, on_start, progress), stream)
            except StationBusy:  # the rig never ran it (faulted or stopping): the job stays queued
                return
            except Exception as exc:  # a failed capture (or frames that cannot be stored) fails this part
                if not cancel.is_set():
                    self._finish_failed(job.id, f"capture failed: {exc}", state="capturing")
                return
            finally:
                self._capturing = self._capture_t0 = None
            submit_captured(self, job, started, t_captured, cancel, stream)
        finally:  # not handed over to the worker that followed it (failed, cancelled, refused): stop it
            if stream is not None:
                stream.abandon(self.store.raw_dir(job.id))

    def _wait_processed(self, job_id: str) -> None:
        while job_id in self._inflight and not self._stop.is_set():
            time.sleep(0.01)

    def track(self, job_id: str, fut: Future, recipe: str | None = None) -> None:
        """Keep ``fut`` of ``job_id`` in flight until its pool callback."""
        with self._inflight_lock:
            self._inflight[job_id] = fut
        fut.add_done_callback(lambda f: self._processed(job_id, f, recipe))

    # -- pool callbacks (worker-pool thread) -----------------------------
    def _processed(self, job_id: str, fut: Future, recipe: str | None = None) -> None:
        with self._inflight_lock:
            self._inflight.pop(job_id, None)
        if job_id in self.views:  # done at its early verdict: this is the views' completion
            self.views.complete(job_id, fut)
            return
        handoff = self._handoff_s.pop(job_id, None)
        if fut.cancelled():
            self.publish_state()
            return
        exc = fut.exception()
        if isinstance(exc, BrokenProcessPool):
            if self._stop.is_set():
                return  # our own shutdown ended the workers: the job stays processing, recovered at the next start
            job = self.store.get(job_id)
            self.pool.restart()
            if job is not None and job.state == "processing" and job.attempts < 2:
                self.process(job)
            else:
                self._finish_failed(job_id, "worker process died while processing (twice)")
            return
        if exc is not None:
            self._finish_failed(job_id, f"processing failed: {exc}")
            return
        res = fut.result()
        judged = self.judged(job_id, res["report"], recipe, handoff)
        if judged is None:
            return
        job, pending = self.views.finish(job_id, judged, res["artifacts"], early=False)
        if job is None and pending:  # the early report judged the part meanwhile: complete its listing
            self.views.complete(job_id, fut)
        elif job is not None:
            self.finished(job)

    def judged(self, job_id: str, report: dict, recipe: str | None, handoff: float | None = None) -> tuple | None:
        """``(verdict, metrics)`` of a worker's report (:func:`server.early.judge`; ``handoff``: the raw/ write,
        unless the capture's record still has it); ``None`` after failing the job (its recipe left the profile)."""
        try:
            return judge(self.profile, report, recipe, self._handoff_s.pop(job_id, handoff))
        except UnknownRecipe as exc:  # a job recovered after its recipe left the profile
            self._finish_failed(job_id, f"cannot judge the part: {exc}")
            return None

    def _finish_failed(self, job_id: str, reason: str, state: str = "processing") -> None:
        job = self.store.transition(job_id, (state,), "failed", error=reason, finished_at=time.time())
        if job is not None:
            self.finished(job)

    def finished(self, job: Job, archive: bool = True) -> None:
        """Record, announce and (``archive``) archive the frames of a job that just became final."""
        self.metrics.observe_job(job)
        self.announce(job)
        self._publish_progress(job, job.state, 1, 1)
        if archive and self.store.raw_dir(job.id).is_dir():
            self.archiver.submit(job.id)
        for gone in self.store.enforce_retention(self.retention):
            self.broker.publish(InspectionDeleted(gone))

    def _publish_progress(self, job: Job, stage: str, done: int, total: int) -> None:
        """Publish ``stage`` of ``job`` and keep it in :attr:`in_flight` while the part is not final."""
        event = ProgressEvent(job.id, job.part_id, stage, done, total)
        with self._progress_lock:
            if stage in ("capture", "processing"):
                self._progress[job.id] = event
            else:
                self._progress.pop(job.id, None)
        self.broker.publish(event)

    def stage(self, job_id: str, step: str) -> None:
        """A worker started pipeline stage ``step`` of ``job_id`` (``WorkerPool(on_stage=...)``, reader thread).

        Published as a ``processing`` progress event with ``step``, while the
        part is still processing (a late report after its result is dropped).
        """
        from algorithms.pipeline import STAGES

        with self._progress_lock:
            current = self._progress.get(job_id)
            if current is None or current.stage != "processing" or step not in STAGES:
                return
            stages = STAGES if current.step == "dehighlight" or step == "dehighlight" else STAGES[1:]
            event = ProgressEvent(job_id, current.part_id, "processing", stages.index(step), len(stages), step)
            self._progress[job_id] = event
        self.broker.publish(event)

    def announce(self, job: Job) -> None:
        self.broker.publish(InspectionEvent(job))
        self.publish_state()
