"""Image stacks and the folder loader.

An :class:`ImageStack` is what every solver takes: ``k`` frames of one scene,
each lit by one light of its light model.

Two folder layouts are read (``docs/datasets.md`` has the full description):

``relief`` (that of ``shared/datasets/uw-psm``)::

    DIR/00.png 01.png ...   one image per light, in light order (natural sort of the names),
                            or the files DIR/filenames.txt names; never mask/dark/ambient/*_gt images
    DIR/lights.txt          optional: k x 3 directions, or a count then k x 3
    DIR/mask.png            optional: object = non-zero
    DIR/dark.png            optional: all-lights-off frame, subtracted
    DIR/ambient.png         optional: general-lighting frame (kept, not subtracted)
    DIR/meta.json           optional: ``pixel_size_mm``, ``lights`` (a light-model dict),
                            ``recorded_keys`` (provenance keys kept but not read)

``diligent`` (the DiLiGenT benchmark, Shi et al. 2016; :mod:`algorithms.diligent`)::

    DIR/filenames.txt       the frame files, in light order (001.png ...: 16-bit RGB)
    DIR/light_directions.txt  k x 3 unit directions (x right, y up, z to the camera)
    DIR/light_intensities.txt k x 3 RGB intensities: each frame's channels are divided by them
    DIR/mask.png            object = non-zero
    DIR/Normal_gt.mat / Normal_gt.png   truth normals (read by :mod:`algorithms.truth`, never a frame)

Intensities are linear: 8-bit values / 255, 16-bit / 65535. Colour images are
kept as ``(k, h, w, 3)`` when asked, otherwise converted to grey as the mean
of R, G and B.

Whatever the folder holds that the loader does not use or overrides is said,
never dropped silently: a :class:`~algorithms.errors.LayoutWarning` (Python
:mod:`warnings`) whose message is also kept in ``ImageStack.meta["warnings"]``
for ``report.json``.

References
----------
.. [1] B. Shi, Z. Mo, Z. Wu, D. Duan, S.-K. Yeung, P. Tan, "A benchmark dataset
   and evaluation for non-Lambertian and uncalibrated photometric stereo",
   IEEE TPAMI 41(2), 2019 (CVPR 2016), the DiLiGenT dataset.
"""

from __future__ import annotations

import json
import os
import re
import struct
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import InitVar, dataclass, field
from pathlib import Path

import numpy as np

from algorithms.errors import (
    CorruptImageError,
    CountMismatchError,
    EmptyStackError,
    LayoutError,
    LayoutWarning,
    LightsError,
    MissingFileError,
    SizeMismatchError,
    StackError,
)
from algorithms.encode import png, write_atomic
from algorithms.lights import DistantLights, LightModel, light_model_from_dict, load_lights_txt, save_lights_txt

__all__ = [
    "ImageStack", "load_stack", "save_stack", "read_image", "IMAGE_SUFFIXES", "list_frames", "read_filenames",
    "detect_layout", "is_frame_name", "write_meta", "LAYOUTS", "META_KEYS_READ", "quantise",
]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".tga", ".jpg", ".jpeg")
#: image stems that are never frames (besides every ``*_gt`` image), compared case-folded
_SPECIAL = {"mask", "dark", "ambient", "normal", "normals"}
#: folder layouts :func:`load_stack` reads (``docs/datasets.md``)
LAYOUTS = ("relief", "diligent")
#: ``meta.json`` keys the loader interprets; ``recorded_keys`` lists the provenance keys it only keeps
META_KEYS_READ = ("pixel_size_mm", "lights", "recorded_keys")
#: the file naming the frames, in light order (DiLiGenT; optional in the relief layout)
FILENAMES = "filenames.txt"
_KIND_NAMES = {"near": "near-field", "distant": "distant"}
#: keys :func:`load_stack` adds to ``ImageStack.meta`` (never written back to ``meta.json``)
_LOADER_KEYS = ("source", "layout", "files", "light_source", "warnings")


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

    Parameters
    ----------
    finite : bool, optional
        Construction only (not kept: a ``dataclasses.replace`` checks again): the caller has found every
        frame finite already (the station's worker, frame by frame as they landed), so the stack-wide
        NaN / inf check (a pass over the whole stack) is skipped.
    """

    frames: np.ndarray
    lights: LightModel | None = None
    mask: np.ndarray | None = None
    dark: np.ndarray | None = None
    ambient: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    finite: InitVar[bool] = False

    def __post_init__(self, finite: bool = False):
        f = np.asarray(self.frames)
        if f.ndim not in (3, 4) or (f.ndim == 4 and f.shape[-1] != 3):
            raise StackError(f"frames must be (k, h, w) or (k, h, w, 3), got shape {f.shape}")
        if f.shape[0] < 1 or f.shape[1] < 1 or f.shape[2] < 1:
            raise StackError(f"frames must be non-empty, got shape {f.shape}")
        self.frames = f.astype(np.float32, copy=False)
        # no (k, h, w) temporary: min and max propagate NaN, and are finite iff every value is
        if not finite and not (np.isfinite(self.frames.min()) and np.isfinite(self.frames.max())):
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
    MissingFileError
        The file does not exist.
    CorruptImageError
        The file is empty or cannot be decoded.
    """
    path = Path(path)
    img, rgb = _decode(path)
    return _to_float(img, rgb, colour, path)


def _decode(path: Path) -> tuple[np.ndarray, bool]:
    """The file's pixels as stored (uint8 / uint16 / float; RGB order) and whether they are colour."""
    import cv2

    if not path.is_file():
        raise MissingFileError("file not found", path)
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
        return img, img.ndim == 3
    buf = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise CorruptImageError("cannot decode image (corrupt or unsupported format)", path)
    if img.ndim == 3:
        if img.shape[-1] == 4:
            img = img[..., :3]
        return img[..., ::-1], True  # BGR -> RGB
    return img, False


#: float32 scale of each integer pixel type to [0, 1]
_INT_SCALE = {np.dtype(np.uint8): np.float32(1 / 255), np.dtype(np.uint16): np.float32(1 / 65535)}


def _to_float(img: np.ndarray, rgb: bool, colour: bool, path: Path) -> np.ndarray:
    """Decoded pixels -> contiguous float32 in [0, 1] (grey or RGB as asked)."""
    if img.dtype in _INT_SCALE:
        out = np.multiply(img, _INT_SCALE[img.dtype], dtype=np.float32)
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


def _read_into(path: Path, out: np.ndarray, *, colour: bool, first: Path) -> None:
    """Decode ``path`` into the float32 frame ``out`` (grey 8/16-bit: one pass, no temporary float image)."""
    img, rgb = _decode(path)
    if img.shape[:2] != out.shape[:2]:
        raise SizeMismatchError(f"image is {img.shape[:2]}, {first.name} is {out.shape[:2]}", path)
    if not rgb and not colour and img.dtype in _INT_SCALE:
        np.multiply(img, _INT_SCALE[img.dtype], out=out, dtype=np.float32)
    else:
        out[...] = _to_float(img, rgb, colour, path)


def _natural_key(path: Path) -> list:
    """Sort key: digit runs compare as numbers (``2.png`` before ``10.png``), the rest case-folded."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name.casefold())]


def is_frame_name(name: str) -> bool:
    """Whether an image file name may be a frame in the ``relief`` layout.

    Not frames: ``mask``, ``dark``, ``ambient``, ``normal``/``normals`` and
    every ``*_gt`` image (``Normal_gt.png``, ``foil_gt.png``, ...), any case;
    hidden files; non-image suffixes.
    """
    p = Path(name)
    stem = p.stem.casefold()
    return (p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")
            and stem not in _SPECIAL and not stem.endswith("_gt"))


def list_frames(folder: str | Path) -> list[Path]:
    """The frame files of a ``relief``-layout folder, in light order.

    ``filenames.txt`` when the folder has one (see :func:`read_filenames`);
    otherwise every image :func:`is_frame_name` accepts, in natural order
    (``2.png`` before ``10.png``; zero-padded names sort as before).
    """
    folder = Path(folder)
    if (folder / FILENAMES).is_file():
        return read_filenames(folder / FILENAMES)
    return sorted((p for p in folder.iterdir() if is_frame_name(p.name) and p.is_file()), key=_natural_key)


def read_filenames(path: str | Path) -> list[Path]:
    """The frame files a ``filenames.txt`` names, one per line, in light order.

    Blank lines and ``#`` comments are skipped. Names are relative to the
    file's folder and may not leave it.

    Raises
    ------
    LayoutError
        The file cannot be read, names nothing, names a file twice or a path
        outside its folder.
    MissingFileError
        A named file does not exist (the error names it and the line).
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()  # -sig: a byte-order mark is no part of a name
    except (OSError, UnicodeDecodeError) as exc:
        raise LayoutError(f"cannot read the frame list: {exc}", path) from exc
    files: list[Path] = []
    seen: dict[str, int] = {}
    for lineno, line in enumerate(lines, 1):
        name = line.split("#", 1)[0].strip()
        if not name:
            continue
        rel = Path(name)
        if rel.is_absolute() or ".." in rel.parts:
            raise LayoutError(f"line {lineno}: {name!r} is outside the folder", path)
        if name in seen:
            raise LayoutError(f"line {lineno}: {name!r} is already named on line {seen[name]}", path)
        seen[name] = lineno
        f = path.parent / rel
        if not f.is_file():
            raise MissingFileError(f"named on line {lineno} of {path.name} but not found", f)
        files.append(f)
    if not files:
        raise LayoutError("names no frame", path)
    return files


def detect_layout(folder: str | Path) -> str:
    """``"diligent"`` when ``folder`` holds ``light_directions.txt``, else ``"relief"``."""
    return "diligent" if (Path(folder) / "light_directions.txt").is_file() else "relief"


class _Notes(list):
    """Loader warnings: each is issued as a :class:`LayoutWarning` and kept for the report."""

    def warn(self, message: str) -> None:
        self.append(message)
        warnings.warn(message, LayoutWarning, stacklevel=4)


def _read_meta(folder: Path, notes: _Notes) -> dict:
    """``folder/meta.json`` as a dict (``{}`` when absent); warns about keys the loader does not use."""
    path = folder / "meta.json"
    if not path.is_file():
        return {}
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise StackError(f"cannot parse meta.json: {exc}", path) from exc
    if not isinstance(meta, dict):
        raise StackError("meta.json must hold a JSON object", path)
    recorded = meta.get("recorded_keys", [])
    if not isinstance(recorded, list) or not all(isinstance(k, str) for k in recorded):
        raise LayoutError("'recorded_keys' must be a list of key names", path)
    ps = meta.get("pixel_size_mm")
    if ps is not None and (isinstance(ps, bool) or not isinstance(ps, (int, float)) or not np.isfinite(ps) or ps <= 0):
        raise LayoutError(f"'pixel_size_mm' must be a number > 0 (mm), got {ps!r}", path)
    if "lights" in meta and not isinstance(meta["lights"], dict):
        raise LightsError(f"'lights' must be a light-model object, got {type(meta['lights']).__name__}", path)
    unused = sorted(set(meta) - set(META_KEYS_READ) - set(recorded))
    if unused:
        notes.warn(f"{path}: key(s) {', '.join(map(repr, unused))} not used by the loader (it reads "
                   f"{', '.join(META_KEYS_READ)}; provenance keys belong in 'recorded_keys'): check for a typo")
    return meta


def _meta_light_model(meta: dict, k: int, path: Path) -> LightModel:
    try:
        model = light_model_from_dict(meta["lights"])
    except LightsError as exc:
        raise LightsError(f"'lights': {exc.reason}", path) from None
    except (KeyError, TypeError, ValueError) as exc:
        raise LightsError(f"'lights' is not a valid light model ({type(exc).__name__}: {exc})", path) from None
    if model.k != k:
        raise CountMismatchError(f"'lights' has {model.k} lights for {k} images", path)
    return model


def _choose_lights(folder: Path, given, meta: dict, k: int, light_files: tuple[str, ...],
                   notes: _Notes) -> tuple[LightModel | None, str | None]:
    """The light model and where it came from.

    ``given`` (a model, or a file) wins. Otherwise every light model the folder
    holds is read (``light_files`` in priority order, then ``meta.json``'s
    ``lights``); a near-field model is preferred to distant ones (a distant
    file next to it is a flat approximation of the same rig), and when the
    folder holds more than one model a :class:`LayoutWarning` says which one
    is used and which are ignored.
    """
    if given is not None and not isinstance(given, (str, Path)):
        if given.k != k:
            raise CountMismatchError(f"{given.k} lights for {k} images", folder)
        return given, "given light model"
    if given is not None:
        return load_lights_txt(given, k=k), str(given)
    found = [(name, load_lights_txt(folder / name, k=k)) for name in light_files if (folder / name).is_file()]
    if "lights" in meta:
        found.append(("meta.json 'lights'", _meta_light_model(meta, k, folder / "meta.json")))
    if not found:
        return None, None
    near = [f for f in found if not f[1].is_distant]
    source, model = near[0] if near else found[0]
    ignored = [f"{name} ({_KIND_NAMES[m.kind]})" for name, m in found if name != source]
    if ignored:
        why = "near-field is preferred" if near else f"{source} comes first"
        notes.warn(f"{folder}: {len(found)} light models; using the {_KIND_NAMES[model.kind]} model from {source} "
                   f"({why}) and ignoring {', '.join(ignored)}")
    return model, source


def _png_size(path: Path) -> tuple[int, int] | None:
    """``(h, w)`` from a PNG file's ``IHDR`` chunk (PNG spec, section 11.2.2), or None for another file."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", head[16:24])
    return (h, w) if h > 0 and w > 0 else None


def _read_frames(files: list[Path], *, colour: bool, scale: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
    """``(k, h, w[, 3])`` float32 frames, and whether they are finite by construction.

    ``scale`` ``(k, 3)`` divides each frame's R, G, B before grey conversion (the frames are then
    checked by :class:`ImageStack`: a zero intensity makes them infinite). Files are decoded by a few
    threads (libpng / zlib in OpenCV release the GIL) straight into one preallocated stack: a grey
    8/16-bit frame costs its decode and one conversion pass, no further copy. When the first file is
    a PNG its header gives the stack's size, so the first frame is decoded by the pool too, beside
    the others. Integer pixels scaled to [0, 1] are finite, and float TIFFs are checked as they are
    decoded (:func:`_to_float`), so without ``scale`` the stack needs no check of its own.
    """
    if scale is not None:  # per-channel light intensities (DiLiGenT): the general path
        def convert(i: int) -> np.ndarray:
            img = read_image(files[i], colour=True) / scale[i].astype(np.float32)
            return img if colour else img.mean(axis=-1, dtype=np.float32)
    else:
        def convert(i: int) -> np.ndarray:
            return read_image(files[i], colour=colour)

    size = _png_size(files[0]) if scale is None else None
    first = None if size is not None else convert(0)
    frame_shape = size + ((3,) if colour else ()) if size is not None else first.shape
    frames = np.empty((len(files),) + frame_shape, np.float32)
    if first is not None:
        frames[0] = first

    def read(i: int) -> None:
        if scale is None:
            _read_into(files[i], frames[i], colour=colour, first=files[0])
            return
        img = convert(i)
        if img.shape != first.shape:
            raise SizeMismatchError(f"image is {img.shape[:2]}, {files[0].name} is {first.shape[:2]}", files[i])
        frames[i] = img

    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        for fut in [pool.submit(read, i) for i in range(0 if first is None else 1, len(files))]:
            fut.result()  # re-raises the first typed error, in file order
    return frames, scale is None


def _read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    m = read_image(path)
    if m.shape != shape:
        raise SizeMismatchError(f"mask is {m.shape}, images are {shape}", path)
    mask = m > 0
    if not mask.any():
        raise StackError("mask selects no pixel", path)
    return mask


def load_stack(
    folder: str | Path,
    *,
    lights: str | Path | LightModel | None = None,
    mask: str | Path | None = None,
    colour: bool = False,
    subtract_dark: bool = True,
    layout: str | None = None,
) -> ImageStack:
    """Load a dataset folder into an :class:`ImageStack`.

    Parameters
    ----------
    folder : path
        Dataset folder (see the module docstring and ``docs/datasets.md``).
    lights : path or light model, optional
        Overrides the folder's light model(s).
    mask : path, optional
        Overrides ``folder/mask.png``.
    colour : bool
        Keep RGB frames as ``(k, h, w, 3)``.
    subtract_dark : bool
        Subtract ``dark.png`` from every frame (clipped at 0) when present.
    layout : {"relief", "diligent"}, optional
        Folder layout; default :func:`detect_layout`.

    Returns
    -------
    ImageStack
        ``meta`` holds ``meta.json``'s keys (``lights`` aside) and ``source``,
        ``layout``, ``files`` (frame names in light order), ``light_source``
        (where the light model came from) and ``warnings`` (the
        :class:`~algorithms.errors.LayoutWarning` messages issued).

    Raises
    ------
    EmptyStackError, MissingFileError, CorruptImageError, SizeMismatchError, CountMismatchError, LightsError, LayoutError
        Each names the offending file.

    Warns
    -----
    LayoutWarning
        ``meta.json`` keys the loader does not use; more than one light model
        in the folder (names the one used); a DiLiGenT folder without
        ``light_intensities.txt``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise EmptyStackError("not a folder", folder)
    layout = layout or detect_layout(folder)
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; expected one of {', '.join(LAYOUTS)}")
    notes = _Notes()
    scale = None
    if layout == "diligent":
        from algorithms.diligent import diligent_files

        files, scale = diligent_files(folder, notes)
        light_files = ("light_directions.txt", "lights.txt")
    else:
        files = list_frames(folder)
        light_files = ("lights.txt",)
        if not files:
            raise EmptyStackError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in folder", folder)
    frames, finite = _read_frames(files, colour=colour, scale=scale)
    shape = frames.shape[1:3]
    meta = _read_meta(folder, notes)
    model, light_source = _choose_lights(folder, lights, meta, len(files), light_files, notes)

    mask_path = Path(mask) if mask is not None else folder / "mask.png"
    mask_arr = _read_mask(mask_path, shape) if mask is not None or mask_path.is_file() else None
    dark = None
    dark_path = folder / "dark.png"
    if dark_path.is_file():
        dark = read_image(dark_path, colour=colour)
        if dark.shape != frames.shape[1:]:
            raise SizeMismatchError(f"dark frame is {dark.shape}, images are {frames.shape[1:]}", dark_path)
        if subtract_dark:
            frames -= dark[None]
            np.maximum(frames, 0, out=frames)
    ambient = None
    if (folder / "ambient.png").is_file():
        ambient = read_image(folder / "ambient.png")
        if ambient.shape != shape:
            raise SizeMismatchError(f"ambient frame is {ambient.shape}, images are {shape}", folder / "ambient.png")

    meta = {k: v for k, v in meta.items() if k not in ("lights", "recorded_keys")}
    meta.update(source=str(folder), layout=layout, files=[f.relative_to(folder).as_posix() for f in files],
                light_source=light_source, warnings=list(notes))
    return ImageStack(frames, model, mask_arr, dark, ambient, meta, finite=finite)  # dark: finite too


def quantise(img: np.ndarray, bits: int) -> np.ndarray:
    """Linear [0, 1] float image -> ``uint8`` (bits=8) or ``uint16`` (bits=16), rounded and clipped."""
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    scale = 255 if bits == 8 else 65535
    return np.clip(np.rint(img * scale), 0, scale).astype(np.uint8 if bits == 8 else np.uint16)


def frames_fit_png16(frames: np.ndarray) -> bool:
    """True if 16-bit PNG holds ``frames`` exactly: every value in [0, 1] and a multiple of 1/65535.

    Examples
    --------
    >>> frames_fit_png16(np.array([0, 1, 300 / 65535], np.float32))
    True
    >>> frames_fit_png16(np.array([0.5, 1.2], np.float32))
    False
    """
    f = np.asarray(frames, dtype=np.float64)
    if f.size == 0:
        return True
    if not (np.isfinite(f).all() and f.min() >= 0 and f.max() <= 1):
        return False
    scaled = f * 65535  # float32 holds n / 65535 to within 0.004 of a step
    return bool(np.abs(scaled - np.rint(scaled)).max() <= 0.02)


def _float_tiff(frame: np.ndarray) -> bytes:
    """Uncompressed float32 TIFF bytes of one frame."""
    import io

    import tifffile

    buf = io.BytesIO()
    tifffile.imwrite(buf, np.ascontiguousarray(frame, dtype=np.float32))
    return buf.getvalue()


def save_stack(stack: ImageStack, folder: str | Path, *, bits: int = 16, extra_meta: dict | None = None,
               lossless: bool = False) -> list[Path]:
    """Write ``stack`` in the folder layout :func:`load_stack` reads.

    Frames go to ``00.png``, ``01.png``, ... as ``bits``-bit PNG (8 or 16) of
    the linear values in [0, 1]. With ``lossless``, frames the PNG would
    change (values outside [0, 1], or not exactly ``n / 65535``: rescaled
    exposures, flat-field gains, float uploads) are written as float32 TIFF
    ``00.tif``, ... instead, so loading the folder gives back the very same
    arrays (:func:`frames_fit_png16`). The mask goes to ``mask.png``; distant lights to
    ``lights.txt`` (and near-field ones as a light-model dict in
    ``meta.json``); ``stack.meta`` plus ``extra_meta`` to ``meta.json``, with
    ``recorded_keys`` listing every key the loader keeps but does not read
    (so loading the folder back warns about none of them). Each file is
    written atomically. Returns the paths written.
    """
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    width = max(2, len(str(stack.k - 1)))
    as_tiff = lossless and not frames_fit_png16(stack.frames)
    written = []
    for i in range(stack.k):
        if as_tiff:
            p = folder / f"{i:0{width}d}.tif"
            write_atomic(p, _float_tiff(stack.frames[i]))
        else:
            p = folder / f"{i:0{width}d}.png"
            write_atomic(p, png(quantise(stack.frames[i], 16 if lossless else bits)))
        written.append(p)
    if stack.mask is not None:
        p = folder / "mask.png"
        write_atomic(p, png(stack.mask))
        written.append(p)
    meta = {**stack.meta, **(extra_meta or {})}
    if isinstance(stack.lights, DistantLights):
        save_lights_txt(folder / "lights.txt", stack.lights)
        written.append(folder / "lights.txt")
    elif stack.lights is not None:
        meta["lights"] = stack.lights.to_dict()
    if stack.pixel_size_mm is not None:
        meta.setdefault("pixel_size_mm", stack.pixel_size_mm)
    written.append(write_meta(folder, meta))
    return written


def write_meta(folder: str | Path, meta: dict) -> Path:
    """Write ``folder/meta.json`` (atomically) from a stack's ``meta``.

    The keys the loader adds (``source``, ``files``, ``layout``,
    ``light_source``, ``warnings``) are dropped; ``recorded_keys`` lists every
    other key the loader does not read, so loading the folder back warns
    about none of them. Arrays are written as lists. Returns the path.
    """
    out = {k: v for k, v in meta.items() if k not in _LOADER_KEYS and k != "recorded_keys"}
    out["recorded_keys"] = sorted(set(out) - set(META_KEYS_READ))
    text = json.dumps(out, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    return write_atomic(Path(folder) / "meta.json", text.encode())
