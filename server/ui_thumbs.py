"""The page's small JPEGs of an inspection's views, made once and kept next to the inspection.

A thumbnail (96 px, the list of last inspections) or a large view's preview
(:data:`server.ui_detail.VIEW_PREVIEW_PX`, the last part on ``/``) is made
from the stored PNG view (decode, area-average scale-down, JPEG encode:
:func:`server.ui_detail.thumbnail`) the first time it is asked for, then
written to ``<job folder>/ui/<view stem>-<px>.jpg`` (atomically: a
temporary file renamed), so neither a second request nor a daemon restart
decodes the PNG again. A stored JPEG older than its PNG (the part was
reprocessed after a crash and its views rewritten) is made again. The
folder goes with the inspection (``JobStore.delete`` removes the job folder).

:func:`stored` answers only what is already made (no decoding): the page
renders a made thumbnail inline as a ``data:`` URI (no request, so the list
costs no round trip with or without JavaScript) and links the others to
``/ui/inspections/{id}/thumb/NAME``, which makes and stores them.

:class:`Maker` makes them ahead: as soon as a part's views are written
(its ``inspection`` event in state ``done`` with every artifact's ETag), one
background thread of the daemon makes the part's list thumbnail and the
preview of its first large view, so the first page load after a part
decodes no PNG (OpenCV releases the GIL while it decodes and encodes).
"""

from __future__ import annotations

import base64
import logging
import os
import queue
import tempfile
import threading
from functools import lru_cache
from pathlib import Path
from typing import Callable

from algorithms.errors import ReliefError
from server import ui_detail
from server.events import InspectionEvent

__all__ = ["jpeg", "stored", "data_uri", "Maker"]

log = logging.getLogger("relief.ui")


def _target(job_dir: Path, view: Path, max_side: int) -> Path:
    return job_dir / "ui" / f"{view.stem}-{int(max_side)}.jpg"


@lru_cache(maxsize=1024)
def _read(path: str, mtime_ns: int) -> bytes:
    return Path(path).read_bytes()


def stored(job_dir: Path, view: Path, max_side: int) -> bytes | None:
    """The JPEG of ``view`` at ``max_side`` px if it is already made and not older than the view, else ``None``
    (never decodes anything)."""
    target = _target(job_dir, view, max_side)
    try:
        made, src = target.stat(), view.stat()
    except OSError:  # not made yet, or the view (or the whole inspection) is gone
        return None
    if made.st_mtime_ns < src.st_mtime_ns:
        return None
    try:
        return _read(str(target), made.st_mtime_ns)
    except OSError:
        return None


def jpeg(job_dir: Path, view: Path, max_side: int) -> bytes:
    """The JPEG of the PNG ``view`` (a file under ``job_dir/out``) scaled to at most ``max_side`` px: the stored
    one when made, else made now and stored.

    Raises
    ------
    algorithms.errors.MissingFileError, algorithms.errors.CorruptImageError
        The view is gone or cannot be decoded.
    """
    data = stored(job_dir, view, max_side)
    if data is not None:
        return data
    data = ui_detail.thumbnail(view, max_side)
    _write(_target(job_dir, view, max_side), data)
    return data


def _write(target: Path, data: bytes) -> None:
    """Store ``data`` at ``target`` atomically; nothing when the job folder went meanwhile (deleted)."""
    try:
        target.parent.mkdir(exist_ok=True)  # not parents: a deleted inspection's folder is not made again
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    except OSError:
        return
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, target)
    except OSError:
        Path(tmp).unlink(missing_ok=True)


def data_uri(data: bytes) -> str:
    """``data:image/jpeg;base64,...`` of a JPEG (the page's CSP allows ``img-src data:``)."""
    return "data:image/jpeg;base64," + base64.b64encode(data).decode("ascii")


def _written(job) -> bool:
    """Every artifact of ``job`` written (none still being encoded by its worker)."""
    return bool(job.artifacts) and not any(a.pending for a in job.artifacts)


class Maker:
    """Make the page's JPEGs of every part whose views are written, in one background thread.

    Parameters
    ----------
    store : server.store.JobStore
        Where the parts' folders are (``job_dir``, ``out_dir``).
    broker : server.events.EventBroker
        Followed for ``inspection`` events.
    ahead : callable
        ``job -> [(PNG view name, px), ...]``: what to make for a finished
        part (``server.ui.jpegs_ahead``).
    recent : int
        The newest parts already stored are made first (the first load after
        a restart or an upgrade: what the page lists).
    """

    def __init__(self, store, broker, ahead: Callable, recent: int = 20):
        self.store, self.ahead = store, ahead
        self._todo: queue.Queue = queue.Queue()
        for job in store.list(state="done", limit=recent) if recent else ():
            if _written(job):
                self._todo.put(job)
        self._thread = threading.Thread(target=self._run, name="relief-ui-jpegs", daemon=True)
        self._thread.start()
        self._stop = broker.listen(self._on_event)

    def _on_event(self, event) -> None:
        if isinstance(event, InspectionEvent) and event.job.state == "done" and _written(event.job):
            self._todo.put(event.job)

    def _run(self) -> None:
        while (job := self._todo.get()) is not None:
            try:
                for name, px in self.ahead(job):
                    jpeg(self.store.job_dir(job.id), self.store.out_dir(job.id) / name, px)
            except (ReliefError, OSError) as exc:  # deleted meanwhile, or a view that cannot be read: made on request
                log.info("page JPEGs of %s not made ahead: %s", job.id, exc)
            finally:
                self._todo.task_done()

    def wait(self) -> None:
        """Return once everything asked for so far is made (tests)."""
        self._todo.join()

    def close(self) -> None:
        """Stop following events and end the thread after what it is making."""
        self._stop()
        self._todo.put(None)
        self._thread.join(timeout=10)
