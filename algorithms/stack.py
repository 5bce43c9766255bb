"""Image stacks and the folder loader.

An :class:`ImageStack` is what every solver takes: ``k`` frames of one scene,
each lit by one light of its light model.

Folder layout (that of ``shared/datasets/uw-psm``)::

    DIR/00.png 01.png ...   one image per light, in light order (any sorted names)
    DIR/lights.txt          optional: k x 3 directions, or a count then k x 3
    DIR/mask.png            optional: object = non-zero
    DIR/dark.png            optional: all-lights-off frame, subtracted
    DIR/ambient.png         optional: general-lighting frame (kept, not subtracted)
    DIR/meta.json           optional: ``pixel_size_mm``, ``lights`` (a light-model dict), ...

Intensities are linear: 8-bit values / 255, 16-bit / 65535. Colour images are
kept as ``(k, h, w, 3)`` when asked, otherwise converted to grey as the mean
of R, G and B.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from algorithms.errors import (
    CorruptImageError,
    CountMismatchError,
    EmptyStackError,
    LightsError,
    SizeMismatchError,
    StackError,
)
from algorithms.encode import png, write_atomic
from algorithms.lights import DistantLights, LightModel, light_model_from_dict, load_lights_txt, save_lights_txt

__all__ = ["ImageStack", "load_stack", "save_stack", "read_image", "IMAGE_SUFFIXES", "list_frames"]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".tga", ".jpg", ".jpeg")
_SPECIAL = {"mask", "dark", "ambient", "foil_gt", "albedo_gt", "depth_gt"}


@dataclass
class ImageStack:
    """Frames of one scene under ``k`` lights.

    Attributes
    ----------
    frames : (k, h, w) or (k, h, w, 3) float32 ndarray
        Linear intensities, nominally in [0, 1].
    lights : DistantLights or NearFieldLights
        One light per frame.
    mask : (h, w) bool ndarray, optional
        Pixels to solve; ``None`` means all.
    dark : (h, w) float32 ndarray, optional
        All-lights-off frame (already subtracted by the loader when found).
    ambient : (h, w) float32 ndarray, optional
        General-lighting frame.
    meta : dict
        ``pixel_size_mm``, exposure, rig, capture times, source paths.
    """

    frames: np.ndarray
    lights: LightModel | None = None
    mask: np.ndarray | None = None
    dark: np.ndarray | None = None
    ambient: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        f = np.asarray(self.frames)
        if f.ndim not in (3, 4) or (f.ndim == 4 and f.shape[-1] != 3):
            raise StackError(f"frames must be (k, h, w) or (k, h, w, 3), got shape {f.shape}")
        if f.shape[0] < 1 or f.shape[1] < 1 or f.shape[2] < 1:
            raise StackError(f"frames must be non-empty, got shape {f.shape}")
        self.frames = f.astype(np.float32, copy=False)
        if not np.all(np.isfinite(self.frames)):
            raise StackError("frames contain NaN or infinite values")
        if self.lights is not None and self.lights.k != self.k:
            raise CountMismatchError(f"{self.lights.k} lights for {self.k} frames")
        if self.mask is not None:
            m = np.asarray(self.mask)
            if m.shape != self.shape:
                raise SizeMismatchError(f"mask is {m.shape}, frames are {self.shape}")
            self.mask = m.astype(bool, copy=False)
        for name in ("dark", "ambient"):
            a = getattr(self, name)
            if a is not None:
                a = np.asarray(a, dtype=np.float32)
                if a.shape[:2] != self.shape:
                    raise SizeMismatchError(f"{name} frame is {a.shape[:2]}, frames are {self.shape}")
                setattr(self, name, a)

    @property
    def k(self) -> int:
        return self.frames.shape[0]

    @property
    def shape(self) -> tuple[int, int]:
        """``(h, w)`` of one frame."""
        return self.frames.shape[1], self.frames.shape[2]

    @property
    def is_colour(self) -> bool:
        return self.frames.ndim == 4

    @property
    def pixel_size_mm(self) -> float | None:
        ps = self.meta.get("pixel_size_mm")
        if ps is None and getattr(self.lights, "pixel_size_mm", None) is not None:
            ps = self.lights.pixel_size_mm
        return None if ps is None else float(ps)

    def grey(self) -> np.ndarray:
        """``(k, h, w)`` float32 grey frames (mean of R, G, B for colour stacks)."""
        if not self.is_colour:
            return self.frames
        return self.frames.mean(axis=-1, dtype=np.float32)

    def as_grey(self) -> "ImageStack":
        """This stack with grey frames (a no-op for a grey stack)."""
        if not self.is_colour:
            return self
        return ImageStack(self.grey(), self.lights, self.mask, self.dark, self.ambient, dict(self.meta))

    def solve_mask(self) -> np.ndarray:
        """``(h, w)`` bool: the mask, or every pixel."""
        return np.ones(self.shape, bool) if self.mask is None else self.mask

    def nbytes(self) -> int:
        return int(self.frames.nbytes)


def read_image(path: str | Path, *, colour: bool = False) -> np.ndarray:
    """Read one image as linear float32 in [0, 1].

    Returns ``(h, w)`` (grey, mean of channels) or, with ``colour=True`` and a
    colour file, ``(h, w, 3)`` RGB. 8-bit files are divided by 255, 16-bit by
    65535, float TIFFs are returned as stored.

    Raises
    ------
    CorruptImageError
        The file is missing, empty or cannot be decoded.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise CorruptImageError("file not found", path)
    if path.suffix.lower() in (".tif", ".tiff"):
        import tifffile

        try:
            img = tifffile.imread(str(path))
        except Exception as exc:  # tifffile raises many types for bad files
            raise CorruptImageError(f"cannot decode TIFF: {exc}", path) from exc
        if img.ndim == 3 and img.shape[-1] in (3, 4):
            img = img[..., :3]
        elif img.ndim != 2:
            raise CorruptImageError(f"unsupported TIFF layout {img.shape}", path)
        rgb = img.ndim == 3
    else:
        buf = np.fromfile(str(path), dtype=np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
        if img is None:
            raise CorruptImageError("cannot decode image (corrupt or unsupported format)", path)
        if img.ndim == 3:
            if img.shape[-1] == 4:
                img = img[..., :3]
            img = img[..., ::-1]  # BGR -> RGB
            rgb = True
        else:
            rgb = False
    if img.dtype == np.uint8:
        out = img.astype(np.float32) * np.float32(1 / 255)
    elif img.dtype == np.uint16:
        out = img.astype(np.float32) * np.float32(1 / 65535)
    elif np.issubdtype(img.dtype, np.floating):
        out = img.astype(np.float32)
        if not np.all(np.isfinite(out)):
            raise CorruptImageError("image holds NaN or infinite values", path)
    else:
        raise CorruptImageError(f"unsupported pixel type {img.dtype}", path)
    if rgb and not colour:
        out = out.mean(axis=-1, dtype=np.float32)
    elif colour and not rgb:
        out = np.repeat(out[..., None], 3, axis=-1)
    return np.ascontiguousarray(out)


def list_frames(folder: str | Path) -> list[Path]:
    """The frame files of a dataset folder, sorted, without mask/dark/ground-truth files."""
    folder = Path(folder)
    return sorted(
        p for p in folder.iterdir()
        if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.lower() not in _SPECIAL and not p.name.startswith(".")
    )


def load_stack(
    folder: str | Path,
    *,
    lights: str | Path | LightModel | None = None,
    mask: str | Path | None = None,
    colour: bool = False,
    subtract_dark: bool = True,
) -> ImageStack:
    """Load a dataset folder into an :class:`ImageStack`.

    Parameters
    ----------
    folder : path
        Folder with one image per light (see module docstring).
    lights : path or light model, optional
        Overrides ``folder/lights.txt`` / ``meta.json``'s light model.
    mask : path, optional
        Overrides ``folder/mask.png``.
    colour : bool
        Keep RGB frames as ``(k, h, w, 3)``.
    subtract_dark : bool
        Subtract ``dark.png`` from every frame (clipped at 0) when present.

    Raises
    ------
    EmptyStackError, CorruptImageError, SizeMismatchError, CountMismatchError, LightsError
        Each names the offending file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise EmptyStackError("not a folder", folder)
    files = list_frames(folder)
    if not files:
        raise EmptyStackError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in folder", folder)
    first = read_image(files[0], colour=colour)
    frames = np.empty((len(files),) + first.shape, np.float32)
    frames[0] = first

    def _read_into(i: int) -> None:
        img = read_image(files[i], colour=colour)
        if img.shape != first.shape:
            raise SizeMismatchError(f"image is {img.shape[:2]}, {files[0].name} is {first.shape[:2]}", files[i])
        frames[i] = img

    # decoding (libpng/zlib in OpenCV) releases the GIL: two threads nearly halve the load time
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        for fut in [pool.submit(_read_into, i) for i in range(1, len(files))]:
            fut.result()  # re-raises the first typed error, in file order
    shape = first.shape[:2]

    meta: dict = {}
    meta_path = folder / "meta.json"
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as exc:
            raise StackError(f"cannot parse meta.json: {exc}", meta_path) from exc
        if not isinstance(meta, dict):
            raise StackError("meta.json must hold a JSON object", meta_path)

    model: LightModel | None
    if lights is not None and not isinstance(lights, (str, Path)):
        model = lights
    elif lights is not None:
        model = load_lights_txt(lights, k=len(files))
    elif (folder / "lights.txt").is_file():
        model = load_lights_txt(folder / "lights.txt", k=len(files))
    elif isinstance(meta.get("lights"), dict):
        try:
            model = light_model_from_dict(meta["lights"])
        except LightsError as exc:
            raise LightsError(f"'lights': {exc.reason}", meta_path) from None
        except (KeyError, TypeError, ValueError) as exc:
            raise LightsError(f"'lights' is not a valid light model ({type(exc).__name__}: {exc})", meta_path) from None
        if model.k != len(files):
            raise CountMismatchError(f"'lights' has {model.k} lights for {len(files)} images", meta_path)
    else:
        model = None
    if model is not None and model.k != len(files):
        raise CountMismatchError(f"{model.k} lights for {len(files)} images", folder)

    mask_path = Path(mask) if mask is not None else folder / "mask.png"
    mask_arr = None
    if mask is not None or mask_path.is_file():
        m = read_image(mask_path)
        if m.shape != shape:
            raise SizeMismatchError(f"mask is {m.shape}, images are {shape}", mask_path)
        mask_arr = m > 0
        if not mask_arr.any():
            raise StackError("mask selects no pixel", mask_path)

    dark = None
    dark_path = folder / "dark.png"
    if dark_path.is_file():
        dark = read_image(dark_path, colour=colour)
        if dark.shape != first.shape:
            raise SizeMismatchError(f"dark frame is {dark.shape}, images are {first.shape}", dark_path)
        if subtract_dark:
            frames -= dark[None]
            np.maximum(frames, 0, out=frames)
    ambient = None
    if (folder / "ambient.png").is_file():
        ambient = read_image(folder / "ambient.png")
        if ambient.shape != shape:
            raise SizeMismatchError(f"ambient frame is {ambient.shape}, images are {shape}", folder / "ambient.png")

    meta = dict(meta)
    meta.pop("lights", None)
    meta["source"] = str(folder)
    meta["files"] = [f.name for f in files]
    return ImageStack(frames, model, mask_arr, dark, ambient, meta)


def quantise(img: np.ndarray, bits: int) -> np.ndarray:
    """Linear [0, 1] float image -> ``uint8`` (bits=8) or ``uint16`` (bits=16), rounded and clipped."""
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    scale = 255 if bits == 8 else 65535
    return np.clip(np.rint(img * scale), 0, scale).astype(np.uint8 if bits == 8 else np.uint16)


def save_stack(stack: ImageStack, folder: str | Path, *, bits: int = 16, extra_meta: dict | None = None) -> list[Path]:
    """Write ``stack`` in the folder layout :func:`load_stack` reads.

    Frames go to ``00.png``, ``01.png``, ... as ``bits``-bit PNG (8 or 16) of
    the linear values in [0, 1]; the mask to ``mask.png``; distant lights to
    ``lights.txt`` (and near-field ones as a light-model dict in
    ``meta.json``); ``stack.meta`` plus ``extra_meta`` to ``meta.json``. Each
    file is written atomically. Returns the paths written.
    """
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    width = max(2, len(str(stack.k - 1)))
    written = []
    for i in range(stack.k):
        p = folder / f"{i:0{width}d}.png"
        write_atomic(p, png(quantise(stack.frames[i], bits)))
        written.append(p)
    if stack.mask is not None:
        p = folder / "mask.png"
        write_atomic(p, png(stack.mask))
        written.append(p)
    meta = {k: v for k, v in stack.meta.items() if k not in ("source", "files")}
    meta.update(extra_meta or {})
    if isinstance(stack.lights, DistantLights):
        save_lights_txt(folder / "lights.txt", stack.lights)
        written.append(folder / "lights.txt")
    elif stack.lights is not None:
        meta["lights"] = stack.lights.to_dict()
    if stack.pixel_size_mm is not None:
        meta.setdefault("pixel_size_mm", stack.pixel_size_mm)
    p = folder / "meta.json"
    write_atomic(p, json.dumps(meta, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)).encode())
    written.append(p)
    return written
