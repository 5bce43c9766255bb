"""Persistent job store: SQLite (WAL) rows + one folder per inspection.

Every inspection (hardware capture) and analysis (upload) is one row in
``<data>/jobs.sqlite`` and one folder ``<data>/jobs/<id>/`` holding

``raw/``
    a station capture as the workers take it: raw float32 ``frames.npy``
    (:mod:`server.archive`; written to ``raw.tmp/`` and renamed), until it
    is archived into ``frames/`` after the verdict;
``frames/``
    the image stack in :func:`algorithms.stack.load_stack` layout (an
    upload as staged, or a capture's archive; written to ``frames.tmp/`` and
    renamed, so it is complete or absent);
``out/``
    the pipeline's artifacts (written to ``out.tmp/`` and renamed).

States and their only allowed moves (guarded ``UPDATE ... WHERE state IN``,
so a cancel racing a finish cannot resurrect a job)::

    queued -> capturing -> processing -> done | failed
    queued | capturing | processing -> cancelled | failed

Durability: WAL with ``synchronous=FULL``; a committed row survives ``kill
-9`` and power loss. :meth:`JobStore.recover` runs at start-up (see there).
"""

from __future__ import annotations

import json
import shutil
import sqlite3
import threading
import time
import uuid
from dataclasses import fields
from pathlib import Path

from server.job import ACTIVE_STATES, FINAL_STATES, STATES, Artifact, Job

__all__ = [
    "JobStore",
    "StoreError",
    "QueueFull",
    "IdempotencyConflict",
    "Refused",
    "STATES",
    "ACTIVE_STATES",
    "FINAL_STATES",
]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq             INTEGER PRIMARY KEY AUTOINCREMENT,
    id              TEXT NOT NULL UNIQUE,
    kind            TEXT NOT NULL CHECK (kind IN ('inspection', 'analysis')),
    part_id         TEXT NOT NULL,
    profile         TEXT,
    options         TEXT NOT NULL,
    state           TEXT NOT NULL CHECK (state IN ('queued', 'capturing', 'processing', 'done', 'failed', 'cancelled')),
    error           TEXT,
    created_at      REAL NOT NULL,
    capture_started REAL,
    capture_ended   REAL,
    process_started REAL,
    finished_at     REAL,
    attempts        INTEGER NOT NULL DEFAULT 0,
    verdict         TEXT CHECK (verdict IN ('pass', 'fail') OR verdict IS NULL),
    metrics         TEXT,
    artifacts       TEXT,
    idem_key        TEXT UNIQUE,
    idem_hash       TEXT
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, seq);
CREATE INDEX IF NOT EXISTS jobs_part ON jobs (part_id, seq);
"""

_JSON_FIELDS = ("options", "metrics", "artifacts")


class StoreError(Exception):
    """The job store cannot be opened or written."""


class QueueFull(StoreError):
    """No room for another queued inspection; ``retry_after`` is a hint in seconds."""

    def __init__(self, queued: int, limit: int, retry_after: int):
        self.queued, self.limit, self.retry_after = queued, limit, retry_after
        super().__init__(f"{queued} inspections queued (limit {limit})")


class Refused(StoreError):
    """The caller refused new jobs (e.g. the station is faulted); the message says why."""


class IdempotencyConflict(StoreError):
    """The ``Idempotency-Key`` was already used with a different request body."""

    def __init__(self, key: str, job_id: str):
        self.key, self.job_id = key, job_id
        super().__init__(f"Idempotency-Key {key!r} was used for inspection {job_id} with a different body")


_COLUMNS = frozenset(f.name for f in fields(Job))


_LIGHT_COLUMNS = tuple(f.name for f in fields(Job) if f.name not in ("options", "metrics", "artifacts"))


def _page(columns: str, state: str | None, part_id: str | None, before_seq: int | None) -> tuple[str, list]:
    """SQL (newest first, ``LIMIT ?`` last) and its arguments for one page of jobs."""
    where, args = [], []
    for clause, value in (("state = ?", state), ("part_id = ?", part_id), ("seq < ?", before_seq)):
        if value is not None:
            where.append(clause)
            args.append(value)
    sql = f"SELECT {columns} FROM jobs" + (" WHERE " + " AND ".join(where) if where else "")
    return sql + " ORDER BY seq DESC LIMIT ?", args


def _row(r: sqlite3.Row | None) -> Job | None:
    """A database row as a :class:`~server.job.Job` (JSON columns decoded)."""
    if r is None:
        return None
    d = dict(r)
    for k in _JSON_FIELDS:
        d[k] = json.loads(d[k]) if d[k] is not None else None
    d["artifacts"] = tuple(Artifact.from_dict(a) for a in d["artifacts"] or ())
    return Job(**d)


def _encode(column: str, value):
    """A Python value for ``column`` as stored (JSON text for the JSON columns)."""
    if column not in _COLUMNS or column == "seq":
        raise ValueError(f"unknown job column {column!r}")
    if column == "artifacts" and value is not None:
        value = [a.to_dict() if isinstance(a, Artifact) else a for a in value]
    return json.dumps(value) if column in _JSON_FIELDS and value is not None else value


class JobStore:
    """Thread-safe job store over one SQLite connection.

    Parameters
    ----------
    data_dir : Path
        Holds ``jobs.sqlite`` and ``jobs/<id>/``.
    """

    def __init__(self, data_dir: str | Path):
        self.data_dir = Path(data_dir)
        self.jobs_dir = self.data_dir / "jobs"
        self.jobs_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.data_dir / "jobs.sqlite"
        self._lock = threading.RLock()
        try:
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=10)
            self._db.row_factory = sqlite3.Row
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open job store {self.path}: {exc}") from exc

    # -- folders ---------------------------------------------------------
    def job_dir(self, job_id: str) -> Path:
        return self.jobs_dir / job_id

    def frames_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "frames"

    def raw_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "raw"

    def out_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "out"

    # -- rows ------------------------------------------------------------
    def close(self) -> None:
        with self._lock:
            self._db.close()

    def new_id(self) -> str:
        return uuid.uuid4().hex

    def create(
        self,
        *,
        kind: str,
        part_id: str,
        options: dict,
        profile: str | None = None,
        state: str = "queued",
        job_id: str | None = None,
        idem_key: str | None = None,
        idem_hash: str | None = None,
        max_queued: int | None = None,
        retry_after=lambda queued: 1,
        refuse: str | None = None,
    ) -> tuple[Job, bool]:
        """Insert a job; returns ``(job, created)``.

        With ``idem_key``, an existing job with the same key and ``idem_hash``
        is returned with ``created=False``.

        Raises
        ------
        IdempotencyConflict
            Same key, different body.
        QueueFull
            ``max_queued`` queued inspections already (checked in the same
            transaction as the insert).
        Refused
            ``refuse`` is set (its text is the reason); idempotent replays
            of existing jobs are still answered.
        """
        job_id = job_id or self.new_id()
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                if idem_key is not None:
                    old = _row(self._db.execute("SELECT * FROM jobs WHERE idem_key = ?", (idem_key,)).fetchone())
                    if old is not None:
                        self._db.execute("COMMIT")
                        if old.idem_hash != idem_hash:
                            raise IdempotencyConflict(idem_key, old.id)
                        return old, False
                if refuse is not None:
                    self._db.execute("COMMIT")
                    raise Refused(refuse)
                if max_queued is not None:
                    (queued,) = self._db.execute(
                        "SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND kind = ?", (kind,)
                    ).fetchone()
                    if queued >= max_queued:
                        self._db.execute("COMMIT")
                        raise QueueFull(queued, max_queued, int(retry_after(queued)))
                self._db.execute(
                    "INSERT INTO jobs (id, kind, part_id, profile, options, state, created_at, idem_key, idem_hash)"
                    " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (job_id, kind, part_id, profile, json.dumps(options), state, time.time(), idem_key, idem_hash),
                )
                self._db.execute("COMMIT")
            except sqlite3.Error as exc:
                if self._db.in_transaction:  # SQLite itself rolls back after SQLITE_FULL / SQLITE_IOERR
                    self._db.execute("ROLLBACK")
                raise StoreError(f"cannot write job store: {exc}") from exc
        return self.get(job_id), True

    def get(self, job_id: str) -> Job | None:
        with self._lock:
            return _row(self._db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone())

    def list(self, *, state: str | None = None, part_id: str | None = None, limit: int = 50,
             before_seq: int | None = None) -> list[Job]:
        """Newest first; ``before_seq`` continues a previous page."""
        sql, args = _page("*", state, part_id, before_seq)
        with self._lock:
            return [_row(r) for r in self._db.execute(sql, (*args, limit)).fetchall()]

    def summaries(self, *, state: str | None = None, part_id: str | None = None, limit: int = 50,
                  before_seq: int | None = None) -> list[tuple[Job, int]]:
        """Like :meth:`list`, without decoding options, metrics and artifacts: ``(job, artifact count)``
        pairs whose jobs have empty ``options``, ``metrics`` and ``artifacts`` (cheap list pages)."""
        light = ", ".join(_LIGHT_COLUMNS)
        sql, args = _page(f"{light}, json_array_length(artifacts) AS n_artifacts", state, part_id, before_seq)
        with self._lock:
            rows = self._db.execute(sql, (*args, limit)).fetchall()
        out = []
        for r in rows:
            d = dict(r)
            n = d.pop("n_artifacts") or 0
            out.append((Job(options={}, **d), n))
        return out

    def next_queued(self, kind: str = "inspection") -> Job | None:
        """The oldest queued job of ``kind``."""
        with self._lock:
            return _row(self._db.execute(
                "SELECT * FROM jobs WHERE state = 'queued' AND kind = ? ORDER BY seq LIMIT 1", (kind,)
            ).fetchone())

    def counts(self) -> dict[str, int]:
        """``{state: count}`` for every state (zeros included)."""
        with self._lock:
            rows = self._db.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state").fetchall()
        out = dict.fromkeys(STATES, 0)
        out.update({s: n for s, n in rows})
        return out

    def transition(self, job_id: str, from_states: tuple[str, ...], to_state: str, **fields) -> Job | None:
        """Move ``job_id`` to ``to_state`` if it is in one of ``from_states``.

        ``fields`` are other columns to set (JSON columns take Python
        objects, ``artifacts`` also :class:`~server.job.Artifact`). Returns
        the updated job, or ``None`` when the job was not in ``from_states``
        (or does not exist).

        Raises
        ------
        ValueError
            Unknown state or column.
        """
        if to_state not in STATES:
            raise ValueError(f"unknown state {to_state!r}")
        cols = {"state": to_state, **fields}
        vals = [_encode(k, v) for k, v in cols.items()]
        marks = ",".join("?" for _ in from_states)
        sql = f"UPDATE jobs SET {', '.join(f'{k} = ?' for k in cols)} WHERE id = ? AND state IN ({marks})"
        with self._lock:
            try:
                n = self._db.execute(sql, (*vals, job_id, *from_states)).rowcount
            except sqlite3.Error as exc:
                raise StoreError(f"cannot write job store: {exc}") from exc
            return self.get(job_id) if n else None

    def delete(self, job_id: str) -> bool:
        """Delete a finished job's row and folder; ``False`` if absent or still active."""
        with self._lock:
            n = self._db.execute(
                f"DELETE FROM jobs WHERE id = ? AND state IN ({','.join('?' * len(FINAL_STATES))})",
                (job_id, *FINAL_STATES),
            ).rowcount
        if n:
            shutil.rmtree(self.job_dir(job_id), ignore_errors=True)
        return bool(n)

    def enforce_retention(self, keep: int) -> list[str]:
        """Delete the oldest finished jobs beyond ``keep``; returns their ids."""
        with self._lock:
            ids = [r[0] for r in self._db.execute(
                f"SELECT id FROM jobs WHERE state IN ({','.join('?' * len(FINAL_STATES))})"
                " ORDER BY seq DESC LIMIT -1 OFFSET ?", (*FINAL_STATES, keep),
            ).fetchall()]
        return [i for i in ids if self.delete(i)]

    def integrity_check(self) -> str:
        """``PRAGMA integrity_check`` result (``"ok"`` when healthy)."""
        with self._lock:
            return self._db.execute("PRAGMA integrity_check").fetchone()[0]

    def writable(self) -> bool:
        """Whether a write transaction and a file write in ``jobs/`` both succeed."""
        try:
            with self._lock:
                self._db.execute("BEGIN IMMEDIATE")
                self._db.execute("ROLLBACK")
            probe = self.jobs_dir / ".probe"
            probe.write_bytes(b"")
            probe.unlink()
            return True
        except (sqlite3.Error, OSError):
            return False

    # -- start-up --------------------------------------------------------
    def recover(self) -> dict[str, list[str]]:
        """Make every job left behind by a crash well-defined.

        - ``capturing`` -> ``failed`` with error ``interrupted`` (the capture
          cannot be resumed; the part must be presented again);
        - ``processing`` with complete frames on disk (a readable raw
          hand-off ``raw/``, or ``frames/``) -> kept ``processing`` and
          returned under ``"reprocess"`` for resubmission; without frames ->
          ``failed`` (``interrupted: frames missing``);
        - finished jobs that still have ``raw/`` (the daemon stopped between
          the verdict and the archive) are returned under ``"archive"``;
        - ``queued`` stays queued; half-written ``*.tmp`` folders and job
          folders with no row are removed.

        Returns ``{"failed": [...], "reprocess": [...], "archive": [...]}``.
        """
        from server.archive import raw_readable

        failed, reprocess = [], []
        now = time.time()
        for job in self.list(state="capturing", limit=1_000_000):
            if self.transition(job.id, ("capturing",), "failed", error="interrupted", finished_at=now):
                failed.append(job.id)
        for job in self.list(state="processing", limit=1_000_000):
            shutil.rmtree(self.job_dir(job.id) / "out.tmp", ignore_errors=True)
            if self.frames_dir(job.id).is_dir() or raw_readable(self.raw_dir(job.id)):
                reprocess.append(job.id)
            elif self.transition(job.id, ("processing",), "failed",
                                 error="interrupted: frames missing", finished_at=now):
                failed.append(job.id)
        with self._lock:
            known = {r[0] for r in self._db.execute("SELECT id FROM jobs").fetchall()}
            final = {r[0] for r in self._db.execute(
                f"SELECT id FROM jobs WHERE state IN ({','.join('?' * len(FINAL_STATES))})", FINAL_STATES)}
        archive = sorted(i for i in final if self.raw_dir(i).is_dir())
        for d in self.jobs_dir.iterdir():
            if d.is_dir() and d.name not in known:
                shutil.rmtree(d, ignore_errors=True)
            elif d.is_dir():
                for tmp in d.glob("*.tmp"):
                    shutil.rmtree(tmp, ignore_errors=True)
        return {"failed": failed, "reprocess": sorted(reprocess, key=lambda i: self.get(i).seq),
                "archive": sorted(archive, key=lambda i: self.get(i).seq)}
