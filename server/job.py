"""The job as the daemon passes it around: one typed, immutable row of the store.

A :class:`Job` is what :class:`server.store.JobStore` returns (``get``,
``list``, ``create``, ``transition``) and what the job runner, the metrics,
the API and the status page read. It is frozen: a state change is a new
``Job`` from :meth:`JobStore.transition`, never an edit in place, so a job
handed to an event listener cannot change under it.

Times are Unix seconds (float, UTC); ``None`` until the stage is reached.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Literal, get_args

__all__ = ["Job", "Artifact", "JobState", "JobKind", "Verdict", "STATES", "ACTIVE_STATES", "FINAL_STATES"]

JobState = Literal["queued", "capturing", "processing", "done", "failed", "cancelled"]
JobKind = Literal["inspection", "analysis"]
Verdict = Literal["pass", "fail"]

STATES: tuple[str, ...] = get_args(JobState)
ACTIVE_STATES: tuple[str, ...] = ("queued", "capturing", "processing")
FINAL_STATES: tuple[str, ...] = ("done", "failed", "cancelled")


@dataclass(frozen=True)
class Artifact:
    """One file the pipeline wrote into the job's ``out/`` (or ``frames/...``).

    Attributes
    ----------
    name : str
        Path relative to ``out/`` (``frames/NN.png`` for the stored frames).
    media_type : str
    bytes : int or None
        File size; ``None`` while the worker is still encoding and writing it
        (a station capture is ``done`` at its verdict, before its views are
        written: :meth:`server.job_runner.JobRunner.early`).
    etag : str or None
        Content hash (served as the HTTP ``ETag``); ``None`` while not written.
    """

    name: str
    media_type: str
    bytes: int | None
    etag: str | None

    @property
    def pending(self) -> bool:
        """Listed, but not written yet (a request for it waits: :meth:`server.job_runner.JobRunner.written`)."""
        return self.etag is None

    @classmethod
    def from_dict(cls, d: dict) -> "Artifact":
        size = d["bytes"]
        return cls(name=d["name"], media_type=d["media_type"], bytes=None if size is None else int(size),
                   etag=d["etag"])

    def to_dict(self) -> dict:
        return {"name": self.name, "media_type": self.media_type, "bytes": self.bytes, "etag": self.etag}


@dataclass(frozen=True)
class Job:
    """One inspection (hardware capture) or analysis (upload), as stored.

    Attributes
    ----------
    seq : int
        Insertion order (the list cursor).
    id : str
        32 hex digits.
    kind : {"inspection", "analysis"}
    part_id : str
    profile : str or None
        Station profile whose processing and verdict apply.
    options : dict
        Keyword arguments of :class:`algorithms.pipeline.Options`, plus ``recipe`` (the profile's
        ``[recipes.NAME]`` the job runs with, or ``None``): see :attr:`pipeline_options`.
    state : {"queued", "capturing", "processing", "done", "failed", "cancelled"}
    error : str or None
        Why the job failed or was cancelled.
    created_at, capture_started, capture_ended, process_started, finished_at : float or None
        Unix seconds.
    attempts : int
        Times the job was submitted to the worker pool.
    verdict : {"pass", "fail"} or None
    metrics : dict or None
        The verdict's figures (:func:`server.verdict.evaluate`) plus timings.
    artifacts : tuple of Artifact
        Empty until ``done``.
    idem_key, idem_hash : str or None
        The ``Idempotency-Key`` and the hash of the body it came with.
    """

    seq: int
    id: str
    kind: JobKind
    part_id: str
    profile: str | None
    options: dict
    state: JobState
    error: str | None
    created_at: float
    capture_started: float | None = None
    capture_ended: float | None = None
    process_started: float | None = None
    finished_at: float | None = None
    attempts: int = 0
    verdict: Verdict | None = None
    metrics: dict | None = None
    artifacts: tuple[Artifact, ...] = ()
    idem_key: str | None = None
    idem_hash: str | None = None

    @property
    def active(self) -> bool:
        """Queued, capturing or processing."""
        return self.state in ACTIVE_STATES

    @property
    def recipe(self) -> str | None:
        """The recipe the job runs with (``None``: the profile's ``[processing]`` and ``[verdict]``)."""
        return self.options.get("recipe")

    @property
    def pipeline_options(self) -> dict:
        """:attr:`options` without the station's own keys: keyword arguments of ``algorithms.pipeline.Options``."""
        return {k: v for k, v in self.options.items() if k != "recipe"}

    def artifact(self, name: str) -> Artifact | None:
        """The artifact called ``name``, or ``None``."""
        return next((a for a in self.artifacts if a.name == name), None)

    def timings(self) -> dict[str, float | None]:
        """``queue_s``, ``capture_s``, ``process_s``, ``total_s`` (``None`` when not reached)."""
        first = self.capture_started if self.capture_started is not None else self.process_started

        def d(a, b):
            return None if a is None or b is None else max(0.0, b - a)

        return {
            "queue_s": d(self.created_at, first),
            "capture_s": d(self.capture_started, self.capture_ended),
            "process_s": d(self.process_started, self.finished_at),
            "total_s": d(self.created_at, self.finished_at),
        }

    def __getitem__(self, key: str) -> Any:
        """Read-only mapping access (``job["state"]``) for scripts written against the old dict rows.

        Raises
        ------
        KeyError
            ``key`` is not a field of :class:`Job`.
        """
        if key not in _FIELDS:
            raise KeyError(key)
        return getattr(self, key)


_FIELDS = frozenset(f.name for f in fields(Job))
