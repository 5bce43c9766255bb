"""Captured frames: the raw hand-off to the workers and the lossless archive written after the verdict.

A station capture reaches the worker pool without any image encoding:

``<job>/raw/``
    ``frames.npy``: the calibrated ``(k, h, w)`` float32 stack exactly as
    the rig handed it over (one ``.npy`` header + the buffer). A station
    capture is written into it by the rig as the frames arrive
    (:func:`raw_buffer`, a mapping of the file), so nothing is copied after
    the capture; any other stack is written with :func:`numpy.save`'s
    layout. ``mask.npy`` when the stack has a mask;
    ``meta.json``: the stack's ``meta`` with the light model as a dict
    (``lights``). The worker maps ``frames.npy``
    (``numpy.load(mmap_mode="c")``: the page cache's pages, never decoded,
    never copied unless written to, and never written back). Written to
    ``raw.tmp/`` and renamed, so it is complete or absent.

``<job>/frames/``
    the archive, in the :func:`algorithms.stack.load_stack` layout of
    today's inspections: ``NN.tif`` (one uncompressed float32 TIFF per
    frame: exact, any TIFF reader opens it), ``lights.txt`` (distant
    lights) or the near-field model in ``meta.json``, ``mask.png``.
    :class:`Archiver` writes it from ``raw/`` on its own thread once the job
    is final (done, failed or cancelled), off the post -> done path: into
    ``frames.tmp/``, every file fsynced, renamed, then ``raw/`` is removed.

The frame artifacts (``frames/NN.tif``, ``image/tiff``) are listed on the
inspection when it is done, before the archive exists: their size is the
TIFF writer's, which depends on the frame shape only
(:func:`archive_listing`), and their ETag names the capture (job id and
frame: a job's frames never change). A request for one before the archive
is written waits for it (:meth:`Archiver.wait`).

Crash safety: ``raw/`` is not fsynced (it is a hand-off through the page
cache: it survives a daemon crash, not a power cut before the archive);
``frames/`` is. On start-up (:meth:`server.store.JobStore.recover`) a
``processing`` job with a readable ``raw/`` is processed again, and a final
job that still has ``raw/`` is archived again (``frames/`` already complete:
only ``raw/`` is removed).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import queue
import shutil
import threading
from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = ["RAW_FRAMES", "raw_buffer", "write_raw", "read_raw", "raw_readable", "write_archive", "archive_listing", "Archiver"]

log = logging.getLogger("relief.archive")

#: the stack's file in ``<job>/raw/``
RAW_FRAMES = "frames.npy"


def raw_buffer(folder: Path, shape: tuple[int, ...]) -> np.ndarray:
    """Create the folder ``folder`` with a ``frames.npy`` of ``shape`` float32, mapped for writing.

    The rig writes the capture's frames straight into it
    (:meth:`drivers.rig.Rig.capture`'s ``stack_buffer``), so :func:`write_raw`
    has no frames to copy afterwards: the pages are in the page cache already,
    where the worker maps them. The file's blocks are allocated first
    (``posix_fallocate``), so a full disk is an ``OSError`` (ENOSPC) here, not
    a ``SIGBUS`` in the middle of the capture.
    """
    folder.mkdir(parents=True)
    path = folder / RAW_FRAMES
    fmt = np.lib.format
    header = {"descr": fmt.dtype_to_descr(np.dtype(np.float32)), "fortran_order": False, "shape": tuple(shape)}
    with open(path, "wb") as fh:
        fmt.write_array_header_1_0(fh, header)
        offset = fh.tell()
        size = offset + int(np.prod(shape)) * 4
        os.posix_fallocate(fh.fileno(), 0, size)
    return np.memmap(path, dtype=np.float32, mode="r+", offset=offset, shape=tuple(shape))


def _mapped_from(frames: np.ndarray, path: Path) -> bool:
    """Whether ``frames`` is (a view of the whole of) the :func:`raw_buffer` mapping of ``path``."""
    base = frames
    while base is not None and not isinstance(base, np.memmap):
        base = base.base
    while isinstance(base, np.memmap) and isinstance(base.base, np.memmap):
        base = base.base
    return (isinstance(base, np.memmap) and base.filename is not None and Path(base.filename).resolve() == path.resolve()
            and frames.dtype == np.float32 and frames.flags.c_contiguous and frames.shape == base.shape)


def write_raw(stack, folder: Path, extra_meta: dict | None = None) -> None:
    """Write ``stack`` into ``folder`` as the raw hand-off (see the module docstring).

    ``folder`` is new, or was made by :func:`raw_buffer` and its ``frames.npy``
    holds the stack's frames already (the rig captured into it): then only the
    mask and ``meta.json`` are written.
    """
    from algorithms.stack import write_meta

    path = folder / RAW_FRAMES
    if not (path.is_file() and _mapped_from(stack.frames, path)):
        if path.is_file():  # the capture's buffer, but the stack's frames are another array (a flat field)
            path.unlink()  # a new file: a mapping of the old one never sees it truncated
        folder.mkdir(parents=True, exist_ok=True)
        _save_npy(path, stack.frames.astype(np.float32, order="C", copy=False))
    if stack.mask is not None:
        _save_npy(folder / "mask.npy", np.ascontiguousarray(stack.mask))
    meta = {**stack.meta, **(extra_meta or {})}
    meta["lights"] = stack.lights.to_dict() if stack.lights is not None else None
    if stack.pixel_size_mm is not None:
        meta.setdefault("pixel_size_mm", stack.pixel_size_mm)
    write_meta(folder, meta)


def _save_npy(path: Path, arr: np.ndarray) -> None:
    """``numpy.save`` through Python's file object, so a full disk raises ``OSError(ENOSPC)``
    ("No space left on device") rather than numpy's byte counts."""
    fmt = np.lib.format
    with open(path, "wb") as fh:
        fmt.write_array_header_1_0(fh, fmt.header_data_from_array_1_0(arr))
        fh.write(memoryview(arr).cast("B"))


def read_raw(folder: Path, frames: np.ndarray | None = None, finite: bool = False):
    """The :class:`~algorithms.stack.ImageStack` of a raw hand-off, its frames mapped (copy-on-write);
    ``frames``: that mapping already (a worker that followed the capture, :mod:`server.capture_stream`),
    ``finite``: found finite frame by frame meanwhile (the stack's own check is skipped).

    Raises
    ------
    ValueError, OSError
        ``frames.npy`` is truncated or not an ``.npy`` file (:func:`numpy.load`).
    """
    from algorithms.lights import light_model_from_dict
    from algorithms.stack import ImageStack

    frames = np.load(folder / RAW_FRAMES, mmap_mode="c") if frames is None else frames
    meta = json.loads((folder / "meta.json").read_text())
    lights = meta.pop("lights", None)
    meta.pop("recorded_keys", None)
    mask = np.load(folder / "mask.npy") if (folder / "mask.npy").is_file() else None
    meta.update(source=str(folder), layout="raw", files=[RAW_FRAMES], light_source="capture", warnings=[])
    return ImageStack(frames, light_model_from_dict(lights) if lights else None, mask, None, None, meta, finite=finite)


def raw_readable(folder: Path) -> bool:
    """Whether ``folder`` holds a complete raw hand-off (``frames.npy`` as long as its header says, and ``meta.json``)."""
    try:
        np.load(folder / RAW_FRAMES, mmap_mode="r")
        json.loads((folder / "meta.json").read_text())
        return True
    except (OSError, ValueError):
        return False


def _frame_names(k: int) -> list[str]:
    width = max(2, len(str(k - 1)))
    return [f"{i:0{width}d}.tif" for i in range(k)]


def _tiff(frame: np.ndarray, fh) -> None:
    """One frame as uncompressed float32 TIFF (the writer of :func:`algorithms.stack.save_stack`'s ``.tif``)."""
    import tifffile

    tifffile.imwrite(fh, np.ascontiguousarray(frame, dtype=np.float32))


@lru_cache(maxsize=16)
def _tiff_bytes(shape: tuple[int, int]) -> int:
    """Size of :func:`_tiff`'s file for a ``shape`` frame (uncompressed: the same for every content)."""
    buf = io.BytesIO()
    _tiff(np.zeros(shape, np.float32), buf)
    return buf.tell()


def archive_listing(job_id: str, k: int, shape: tuple[int, int]) -> list[dict]:
    """The ``frames/NN.tif`` artifacts :func:`write_archive` will write for ``k`` frames of ``shape`` (h, w)."""
    size = _tiff_bytes(tuple(int(v) for v in shape))
    return [{"name": f"frames/{n}", "media_type": "image/tiff", "bytes": size,
             "etag": hashlib.sha256(f"{job_id}/frames/{n}/{size}".encode()).hexdigest()[:32]}
            for n in _frame_names(k)]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_archive(raw: Path, dest: Path) -> None:
    """Write the archive ``dest`` (``<job>/frames/``) from the raw hand-off ``raw``; complete or absent."""
    from algorithms.encode import png
    from algorithms.lights import DistantLights, save_lights_txt
    from algorithms.stack import write_meta

    stack = read_raw(raw)
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        for i, name in enumerate(_frame_names(stack.k)):
            with open(tmp / name, "wb") as fh:
                _tiff(stack.frames[i], fh)
                fh.flush()
                os.fsync(fh.fileno())
        meta = {k: v for k, v in stack.meta.items()}
        if isinstance(stack.lights, DistantLights):
            save_lights_txt(tmp / "lights.txt", stack.lights)
        elif stack.lights is not None:
            meta["lights"] = stack.lights.to_dict()
        if stack.mask is not None:
            (tmp / "mask.png").write_bytes(png(stack.mask))
        write_meta(tmp, meta)
        _fsync_dir(tmp)
        os.replace(tmp, dest)
        _fsync_dir(dest.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


class Archiver:
    """One thread archiving final jobs' raw frames (:func:`write_archive`), oldest first.

    Parameters
    ----------
    store : server.store.JobStore
        Where the job folders are.
    """

    def __init__(self, store):
        self.store = store
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._pending: dict[str, threading.Event] = {}
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="relief-archive", daemon=True)
        self._thread.start()

    def submit(self, job_id: str) -> None:
        """Archive ``job_id``'s ``raw/`` (nothing to do when it has none)."""
        with self._lock:
            if job_id in self._pending:
                return
            self._pending[job_id] = threading.Event()
        self._queue.put(job_id)

    def pending(self) -> list[str]:
        with self._lock:
            return list(self._pending)

    def wait(self, job_id: str, timeout: float) -> bool:
        """Wait until ``job_id`` is archived (``True`` at once when it is not queued)."""
        with self._lock:
            done = self._pending.get(job_id)
        return True if done is None else done.wait(timeout)

    def stop(self, timeout: float = 60.0) -> None:
        """Finish the queued archives (each is complete or absent if cut short), then stop."""
        self._queue.put(None)
        self._thread.join(timeout)

    def _run(self) -> None:
        while (job_id := self._queue.get()) is not None:
            try:
                self.archive(job_id)
            except Exception as exc:  # a deleted job, a full disk: raw/ stays, recovery tries again
                # the text only: a record kept by a log handler must not keep the traceback, whose frames
                # map raw/frames.npy (a deleted job's file would then hold its disk space and pages)
                log.warning("archiving the frames of %s failed: %s", job_id, str(exc))
            try:
                if self.store.get(job_id) is None:  # deleted while archived: nothing of it stays on disk
                    shutil.rmtree(self.store.job_dir(job_id), ignore_errors=True)
            except Exception as exc:  # the store unreadable: the folder stays for the start-up's recovery
                log.warning("checking whether %s was deleted failed: %s", job_id, str(exc))
            finally:
                with self._lock:
                    self._pending.pop(job_id).set()

    def archive(self, job_id: str) -> None:
        """Archive one job now, on the calling thread (the job's folder may be gone: then nothing)."""
        raw, dest = self.store.raw_dir(job_id), self.store.frames_dir(job_id)
        if not raw.is_dir():
            return
        if not dest.is_dir():
            write_archive(raw, dest)
        shutil.rmtree(raw, ignore_errors=True)
