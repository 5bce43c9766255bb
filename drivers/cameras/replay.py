"""Replay camera: serves a recorded dataset folder as if it were a camera.

The folder has the layout :func:`algorithms.stack.load_stack` reads (one image
per light in sorted order, optional ``dark.png`` and ``ambient.png``), e.g. a
folder written by ``relief capture``. A cue picks the file: light ``i`` gets
the ``i``-th frame, ``"dark"`` gets ``dark.png``, ``"ambient"`` gets
``ambient.png``. Without a cue, grabs go through the frames in light order and
wrap around.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from algorithms.errors import StackError
from algorithms.stack import list_frames, read_image
from drivers.cameras.base import CameraSettings, Cue, Frame, ImagerInfo, crop_roi
from drivers.errors import DeviceNotFound, DriverError, NotSupported

__all__ = ["ReplayCamera"]


class ReplayCamera(CameraSettings):
    """Serve the frames of a dataset folder.

    Parameters
    ----------
    folder : path
        Dataset folder (see module docstring).
    roi : (x, y, w, h), optional
        Crop applied to every frame.
    exposure_ms : float
        Reported exposure (the recording's, if known).
    """

    kind = "replay"

    def __init__(self, folder: str | Path, *, roi: tuple[int, int, int, int] | None = None,
                 exposure_ms: float = 1.0):
        self.folder = Path(folder)
        self._roi = None if roi is None else tuple(int(v) for v in roi)
        self._exposure = float(exposure_ms)
        self._gain = 1.0
        self._files: list[Path] = []
        self._next: Cue = 0
        self._count = 0
        self._bits = 16
        self._open = False

    @property
    def k(self) -> int:
        """Number of light frames in the folder."""
        return len(self._files)

    def open(self) -> None:
        if not self.folder.is_dir():
            raise DeviceNotFound("replay folder does not exist", device=str(self.folder))
        self._files = list_frames(self.folder)
        if not self._files:
            raise DeviceNotFound("replay folder holds no images", device=str(self.folder))
        probe = cv2.imread(str(self._files[0]), cv2.IMREAD_UNCHANGED)
        self._bits = 8 if probe is not None and probe.dtype == np.uint8 else 16
        self._next, self._count, self._open = 0, 0, True

    def close(self) -> None:
        self._open = False

    def info(self) -> ImagerInfo:
        shape = None
        if self._roi is not None:
            shape = (self._roi[3], self._roi[2])
        return ImagerInfo(self.kind, f"replay of {self.folder}",
                          {"folder": str(self.folder.resolve()), "frames": len(self._files)}, shape, self._bits)

    def cue(self, shot: Cue) -> None:
        self._next = shot

    def _path_for(self, shot: Cue) -> Path:
        if isinstance(shot, str):
            p = self.folder / f"{shot}.png"
            if not p.is_file():
                raise NotSupported(f"the recording has no {shot} frame ({p.name})", device=str(self.folder))
            return p
        if not 0 <= shot < len(self._files):
            raise NotSupported(f"the recording has {len(self._files)} light frames, light {shot} asked",
                               device=str(self.folder))
        return self._files[shot]

    def grab(self, timeout: float) -> Frame:
        if not self._open:
            raise DriverError("replay camera is not open", device=str(self.folder))
        shot = self._next
        path = self._path_for(shot)
        try:
            img = read_image(path)
        except StackError as exc:
            raise DriverError(f"cannot read recorded frame: {exc.reason}", device=str(path)) from exc
        try:
            img = crop_roi(img, self._roi)
        except ValueError as exc:
            raise DriverError(str(exc), device=str(path)) from None
        self._next = (shot + 1) % len(self._files) if isinstance(shot, int) else 0
        self._count += 1
        return Frame(np.ascontiguousarray(img), time.time(), self._bits, self._exposure, self._gain,
                     self._count, {"source": path.name, "shot": shot})
