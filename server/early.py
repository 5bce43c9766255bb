"""Verdict first on the station path: a capture is ``done`` at its verdict, its views follow.

A local worker processing a station capture (``raw/``) sends its report on
the pool's stage queue as soon as :func:`algorithms.pipeline.run` returns
(:func:`server.workers._report_early`), then encodes and writes the views.
:class:`EarlyVerdicts` (owned by the :class:`~server.job_runner.JobRunner`)
judges the part from that report at once: the job goes ``done`` with its
verdict, metrics and every artifact listed, the views with ``bytes`` and
``etag`` null (:attr:`server.job.Artifact.pending`). When the worker's future
completes, the listing gets the sizes and ETags, the ``inspection`` event is
published once more (same ``done`` state: the shift counters and the OPC UA
server count a part once) and the frames are archived (not before: the
archive would compete with the view encodes, and ``raw/`` stays for a
rewrite). A request for a view before that waits (:meth:`EarlyVerdicts.wait`).

Failure after the verdict (a worker that dies or cannot write): the verdict
stands, the unwritten views leave the listing and ``error`` says
``views not written: ...``; a store that cannot take that listing (a full
disk) leaves the views pending, and waiting requests get what is there. A job
deleted while its views were written (retention, ``DELETE``) loses the files
the worker wrote after the deletion here. A daemon stopped in between finds the job
``done`` with pending views and ``raw/`` on start-up: the pool writes the
views again (:meth:`EarlyVerdicts.rewrite`), then the frames are archived.
Analyses and Dask jobs have no early report: they are ``done`` when their
future completes, listing complete.
"""

from __future__ import annotations

import logging
import shutil
import threading
import time
from concurrent.futures import Future

from server.job import Job
from server.store import StoreError
from server.verdict import evaluate
from server.workers import BrokenProcessPool

__all__ = ["EarlyVerdicts", "UnknownRecipe", "judge"]

log = logging.getLogger("relief.early")


class UnknownRecipe(LookupError):
    """The job names a recipe the profile no longer has (the message names it)."""


def judge(profile, report: dict, recipe: str | None, handoff: float | None) -> tuple[str, dict]:
    """``(verdict, metrics)`` of a worker's report under the profile's limits for ``recipe``
    (``[recipes.NAME.verdict]`` over ``[verdict]``); ``metrics`` with the report's timings, the raw
    hand-off time ``handoff`` (s), and the calibration / simulated-part records.

    Raises
    ------
    UnknownRecipe
        ``recipe`` is not in the profile.
    """
    try:
        limits = profile.verdict_for(recipe)
    except KeyError as exc:
        raise UnknownRecipe(exc.args[0]) from None
    verdict, metrics = evaluate(report, limits, recipe=recipe)
    metrics["timings"] = report.get("timings", {})
    if handoff is not None:  # the capture thread's raw/ write
        metrics["timings"]["handoff"] = handoff
    for key in ("calibration", "simulated_part"):  # versions applied; a simulated line's injected defect
        if key in report:
            metrics[key] = report[key]
    return verdict, metrics


class EarlyVerdicts:
    """The jobs ``done`` at their early verdict whose views are still being written.

    Parameters
    ----------
    runner : server.job_runner.JobRunner
        Its store, pool, archiver and event publishing are used.
    """

    def __init__(self, runner):
        self.runner = runner
        self._lock = threading.Lock()
        self._writing: dict[str, threading.Event] = {}

    def __contains__(self, job_id: str) -> bool:
        with self._lock:
            return job_id in self._writing

    def wait(self, job_id: str, timeout: float) -> bool:
        """Wait until ``job_id``'s views are written (``True`` at once when none are pending)."""
        done = self._writing.get(job_id)
        return True if done is None else done.wait(timeout)

    def finish(self, job_id: str, judged: tuple[str, dict], artifacts: list, *, early: bool) -> tuple[Job | None, bool]:
        """``processing`` -> ``done`` with ``judged`` and ``artifacts``; ``early``: views still pending.

        Returns ``(job, pending)``: the job if this call finished it, and whether its views are being written
        (this early call's, or an early report that came first)."""
        r = self.runner
        with self._lock:
            job = r.store.transition(job_id, ("processing",), "done", finished_at=time.time(), verdict=judged[0],
                                     metrics=judged[1], artifacts=artifacts, error=None)
            if job is not None and early:
                self._writing[job_id] = threading.Event()
            return job, job_id in self._writing

    def report(self, job_id: str, summary: dict) -> None:
        """A worker's early report (``{"report", "artifacts"}``, the pool's reader thread): judge the part now."""
        r = self.runner
        job = r.store.get(job_id)
        if job is None or job.state != "processing":  # finished meanwhile, or a rewrite: the future decides
            return
        judged = r.judged(job_id, summary["report"], job.recipe)
        if judged is not None:
            done, _ = self.finish(job_id, judged, summary["artifacts"], early=True)
            if done is not None:
                r.finished(done, archive=False)

    def complete(self, job_id: str, fut: Future) -> None:
        """The future of a job ``done`` at its early verdict: complete its listing, archive its frames."""
        r = self.runner
        exc = None if fut.cancelled() else fut.exception()
        if isinstance(exc, BrokenProcessPool):
            r.pool.restart()
        if exc is None and not fut.cancelled():
            fields = {"artifacts": fut.result()["artifacts"]}
        else:  # the verdict stands; the views that were never written leave the listing
            job = r.store.get(job_id)
            fields = {"artifacts": [a for a in job.artifacts if not a.pending] if job is not None else [],
                      "error": f"views not written: {exc or 'cancelled'}"}
        try:
            job = r.store.transition(job_id, ("done",), "done", **fields)
            if job is None and r.store.get(job_id) is None:  # deleted (retention, DELETE) while being written
                shutil.rmtree(r.store.job_dir(job_id), ignore_errors=True)  # what the worker wrote since
        except StoreError as exc:  # the store cannot take the listing (a full disk): a start-up rewrites it
            log.error("inspection %s: views' listing not stored: %s", job_id, exc)
            job = None
        finally:
            with self._lock:
                self._writing.pop(job_id).set()  # a request waiting for the views gets what is there now
        if job is not None:
            r.announce(job)  # same state, now with sizes and ETags
            if r.store.raw_dir(job_id).is_dir():
                r.archiver.submit(job_id)
        r.publish_state()

    def rewrite_lost(self, job_ids: list[str]) -> list[str]:
        """Of recovered finished jobs with ``raw/``, :meth:`rewrite` those whose views were lost; returns the
        others (to archive now)."""
        rest = []
        for job_id in job_ids:
            job = self.runner.store.get(job_id)
            if job is not None and any(a.pending for a in job.artifacts):
                self.rewrite(job)
            else:
                rest.append(job_id)
        return rest

    def rewrite(self, job: Job) -> None:
        """Give a ``done`` job whose views were lost (daemon stopped) to the pool again; its verdict stays."""
        with self._lock:
            self._writing[job.id] = threading.Event()
        r = self.runner
        try:
            fut = r.pool.submit(r.store.job_dir(job.id), job.pipeline_options)
        except Exception as exc:  # pool cannot accept work at all
            fut = Future()
            fut.set_exception(exc)
        r.track(job.id, fut)
