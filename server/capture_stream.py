"""A station capture processed while it is captured: a worker consumes the frames as they land.

A capture's lit frames arrive one by one over seconds (the simulated camera at 2448 x 2048: about
6 s for 26 frames), and the rig writes each one, final, into the mapped raw hand-off
``<job>/raw.tmp/frames.npy`` (:func:`server.archive.raw_buffer`,
:meth:`drivers.rig.Rig.capture`'s ``stack_buffer`` and ``landed``). So the job runner submits
the part to the pool as soon as that file exists (:class:`CaptureStream`), and the worker adds
each frame to what can be summed over the frames while the capture goes on
(:class:`algorithms.pipeline.StackFeed`: the near-field ``l2`` normal equations, the foil's frame
statistics); after the last frame only the rest of the pipeline is left.

The daemon and the worker share one small status file next to the frames, ``landed`` (written
atomically: a temporary file renamed over it), whose text is

``n`` (an integer)
    frames ``0 .. n - 1`` are final (written by the capture thread after each frame);
``go``
    the capture is stored (``raw.tmp/`` renamed to ``raw/``, ``meta.json`` written) and the job is
    ``processing``: process it (written by the job runner after that state change, so the
    worker's early verdict always finds the job ``processing``);
``abandoned``
    the job will not be processed from this stream (cancelled at the hand-off, the store refused
    its state): stop.

A capture that fails, is cancelled or cannot be stored removes ``raw.tmp/`` without making a
``raw/``: no status file at all, which the worker reads as abandoned too. An abandoned stream ends
the worker's function with :class:`CaptureAbandoned`; the job runner has not attached that future
to the job, so the job's state is the capture thread's alone (failed or cancelled, as without
streaming). The worker keeps nothing of an abandoned stream: its sums are local to the call.
"""

from __future__ import annotations

import logging
import os
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Callable

import numpy as np

from server.archive import RAW_FRAMES

__all__ = ["LANDED", "POLL_S", "CaptureAbandoned", "CaptureStream", "write_status", "follow"]

log = logging.getLogger("relief.stream")

#: the status file next to the streamed frames (see the module docstring)
LANDED = "landed"
#: seconds between the worker's looks at the status file
POLL_S = 0.01


class CaptureAbandoned(RuntimeError):
    """The capture a worker followed will not be processed from its stream (the message says why)."""


def write_status(folder: Path, text: str) -> None:
    """Write the status ``text`` into ``folder/landed`` atomically (raises ``OSError``)."""
    tmp = folder / f".{LANDED}.tmp"
    try:
        tmp.write_text(text)
        os.replace(tmp, folder / LANDED)
    except OSError:
        tmp.unlink(missing_ok=True)  # a full disk: leave no partial temporary file behind
        raise


def _status(job: Path) -> tuple[str | None, Path | None]:
    """``(text, folder)`` of the job's status file: ``raw.tmp/`` first, then ``raw/`` (the hand-off's rename
    moves it from one to the other between the two reads); ``(None, None)`` when neither has one."""
    for name in ("raw.tmp", "raw"):
        try:
            return (job / name / LANDED).read_text(), job / name
        except FileNotFoundError:
            continue
    return None, None


def _open_frames(job: Path) -> tuple[np.ndarray, int]:
    """The streamed ``(k, h, w)`` float32 frames (a copy-on-write mapping, as
    :func:`server.archive.read_raw`'s) and their file's inode."""
    for name in ("raw.tmp", "raw"):
        try:
            fh = open(job / name / RAW_FRAMES, "rb")
        except FileNotFoundError:
            continue
        with fh:
            fmt = np.lib.format
            version = fmt.read_magic(fh)
            shape, fortran, dtype = (fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0)(fh)
            if fortran or dtype != np.float32 or len(shape) != 3:
                raise CaptureAbandoned(f"{job.name}: {name}/{RAW_FRAMES} is not a (k, h, w) float32 stack")
            return np.memmap(fh, np.float32, "c", offset=fh.tell(), shape=shape), os.fstat(fh.fileno()).st_ino
    raise CaptureAbandoned(f"{job.name}: the capture ended before it was handed over (no raw frames)")


def follow(job: Path, add: Callable[[np.ndarray], None], timeout_s: float) -> np.ndarray | None:
    """Call ``add(frame)`` with each frame of ``job``'s capture as it lands, in order, then wait for ``go``.

    Returns
    -------
    ndarray or None
        The followed ``(k, h, w)`` frames (their pages mapped in this process already) when
        ``raw/frames.npy`` is the file that was followed; None when the stored frames were written
        anew after the capture (e.g. with a flat field applied: what was added is not what is stored).

    Raises
    ------
    CaptureAbandoned
        The stream was abandoned (see the module docstring), or neither a frame nor ``go`` came for
        ``timeout_s`` seconds.
    """
    frames, inode = _open_frames(job)
    k, fed = frames.shape[0], 0
    deadline = time.monotonic() + timeout_s
    while True:
        text, folder = _status(job)
        if text is None or text == "abandoned":
            raise CaptureAbandoned(f"{job.name}: the capture was not handed over for processing")
        n = k if text == "go" else int(text or 0)
        if n > fed:
            deadline = time.monotonic() + timeout_s
        while fed < min(n, k):
            add(frames[fed])
            fed += 1
        if text == "go":
            try:
                return frames if os.stat(folder / RAW_FRAMES).st_ino == inode else None
            except FileNotFoundError:
                raise CaptureAbandoned(f"{job.name}: raw/{RAW_FRAMES} is gone") from None
        if time.monotonic() > deadline:
            raise CaptureAbandoned(f"{job.name}: no frame and no hand-off for {timeout_s:g} s")
        time.sleep(POLL_S)


class CaptureStream:
    """The job runner's side of one streamed capture: start the worker, report frames, hand over or abandon.

    Parameters
    ----------
    submit : callable
        ``submit()`` queues the worker's function (:meth:`server.workers.WorkerPool.submit_capture`)
        and returns its future, or None when the pool cannot stream (then nothing is streamed).
    folder : Path
        The capture's ``raw.tmp/`` (created by the stack buffer before :meth:`start`).
    """

    def __init__(self, submit: Callable[[tuple[int, ...]], Future | None], folder: Path):
        self._submit, self.folder = submit, folder
        self.future: Future | None = None

    def start(self, shape: tuple[int, ...]) -> None:
        """The frames file of ``shape`` exists: write status 0 and submit the worker (rig thread)."""
        try:
            write_status(self.folder, "0")
            self.future = self._submit(shape)
        except Exception as exc:  # a full disk, a broken pool: the part is processed after its capture
            log.warning("%s: not processed during its capture: %s", self.folder.parent.name, exc)
            self.future = None

    def landed(self, n: int) -> None:
        """Frames ``0 .. n - 1`` are final (rig thread)."""
        if self.future is not None:
            try:
                write_status(self.folder, str(n))
            except OSError as exc:  # the worker then waits for go, which covers every frame
                log.warning("%s: frame %d not reported: %s", self.folder.parent.name, n, exc)

    def go(self, raw: Path) -> Future | None:
        """The job is ``processing`` and its capture in ``raw``: let the worker process it; its future
        (None when there is no stream, or the status cannot be written: submit the job as usual)."""
        fut, self.future = self.future, None
        if fut is None:
            return None
        try:
            write_status(raw, "go")
        except OSError as exc:
            log.warning("%s: stream not handed over: %s", raw.parent.name, exc)
            self._end(fut, raw)
            return None
        return fut

    def abandon(self, raw: Path) -> None:
        """The job will not be processed from this stream: stop the worker (idempotent)."""
        fut, self.future = self.future, None
        if fut is not None:
            self._end(fut, raw)

    def _end(self, fut: Future, raw: Path) -> None:
        fut.cancel()  # not started yet: it never runs
        for folder in (self.folder, raw):  # raw.tmp/ removed already: the worker stops by itself
            if folder.is_dir():
                try:
                    write_status(folder, "abandoned")
                except OSError:  # a full disk: no status file reads as abandoned too, and unlinking needs no space
                    try:
                        (folder / LANDED).unlink(missing_ok=True)
                    except OSError as exc:  # the worker stops at its timeout
                        log.warning("%s: stream not abandoned: %s", folder.parent.name, exc)
