"""Encode view arrays to file bytes, and write files atomically.

Pure functions: arrays in, ``bytes`` out, so the daemon can serve or store
them and the CLI can write them with :func:`write_atomic`.

- :func:`png` -- 8- or 16-bit grey / RGB / RGBA PNG (OpenCV's libpng).
- :func:`png_fast` -- the same PNG files, ``sub``-filtered in numpy and deflated by ISA-L
  (4-7x less CPU than libpng at zlib level 1, and no larger): the pipeline's views.
- :func:`npy` -- NumPy ``.npy`` bytes (any dtype, shape preserved).
- :func:`gif` -- animated GIF of ``uint8`` frames (Pillow).
- :func:`write_atomic` -- temp file in the target folder, fsync, rename.
"""

from __future__ import annotations

import io
import os
import struct
import tempfile
import zlib
from pathlib import Path

import cv2
import numpy as np
from isal import isal_zlib
from PIL import Image

__all__ = ["png", "png_fast", "npy", "gif", "write_atomic", "PNG_FILTERS", "PNG_FAST_LEVELS"]


#: PNG row filters :func:`png` can be asked for (``None``: libpng's adaptive choice per row)
PNG_FILTERS = {"none": cv2.IMWRITE_PNG_FILTER_NONE, "sub": cv2.IMWRITE_PNG_FILTER_SUB,
               "up": cv2.IMWRITE_PNG_FILTER_UP, "paeth": cv2.IMWRITE_PNG_FILTER_PAETH}


def _png_pixels(img) -> np.ndarray:
    """``img`` as a uint8 / uint16 array a PNG can hold (bool: 0 / 255); ValueError naming what is wrong."""
    a = np.asarray(img)
    if a.dtype == bool:
        a = a.astype(np.uint8) * np.uint8(255)
    if a.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"png needs uint8 or uint16 pixels, got dtype {a.dtype}")
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (1, 3, 4))) or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"png needs a non-empty (h, w), (h, w, 3) or (h, w, 4) image, got shape {a.shape}")
    return a


def png(img: np.ndarray, *, compression: int = 3, row_filter: str | None = None) -> bytes:
    """PNG bytes of a ``uint8`` or ``uint16`` image.

    Parameters
    ----------
    img : (h, w), (h, w, 3) or (h, w, 4) uint8 or uint16 ndarray
        Grey, RGB or RGBA (channel order R, G, B[, A]). ``bool`` is written as
        0 / 255 grey.
    compression : int
        zlib level 0-9 (0 fastest, 9 smallest). The default 3 is about 3x
        faster than 9 and only a few percent larger on normal maps.
    row_filter : {None, "none", "sub", "up", "paeth"}
        PNG row filter (PNG spec, section 9). ``None`` lets libpng try every
        filter on every row and keep the best; one fixed filter skips that
        search: ``"sub"`` (predict from the left neighbour) encodes the views
        1.5-2.5x faster at zlib level 1 for -15 to +4 % bytes (smooth to noisy
        8-bit views, 1500 x 1500, docs/speed.md).

    Returns
    -------
    bytes
        A complete PNG file; 16-bit input gives a 16-bit PNG.

    Raises
    ------
    ValueError
        Wrong dtype, shape or compression level.
    """
    a = _png_pixels(img)
    if not 0 <= int(compression) <= 9:
        raise ValueError(f"png compression must be 0-9, got {compression}")
    if row_filter is not None and row_filter not in PNG_FILTERS:
        raise ValueError(f"png row_filter must be None or one of {', '.join(PNG_FILTERS)}, got {row_filter!r}")
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    elif a.ndim == 3 and a.shape[2] == 4:
        a = cv2.cvtColor(a, cv2.COLOR_RGBA2BGRA)
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(compression)]
    if row_filter is not None:
        params += [cv2.IMWRITE_PNG_FILTER, PNG_FILTERS[row_filter]]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a), params)
    if not ok:  # pragma: no cover - libpng refuses only on out-of-memory
        raise ValueError(f"PNG encoding failed for shape {a.shape}, dtype {a.dtype}")
    return buf.tobytes()


#: ISA-L compression levels of :func:`png_fast` (0 fastest; 1 is as small as zlib's level 1, 4-7x faster)
PNG_FAST_LEVELS = range(isal_zlib.ISAL_BEST_SPEED, isal_zlib.ISAL_BEST_COMPRESSION + 1)
#: PNG colour type by channel count: grey, (grey + alpha), RGB, RGBA (PNG spec, section 11.2.2)
_PNG_COLOUR = {1: 0, 2: 4, 3: 2, 4: 6}


def _png_chunk(tag: bytes, data) -> bytes:
    crc = zlib.crc32(data, zlib.crc32(tag))
    return struct.pack(">I", len(data)) + tag + bytes(data) + struct.pack(">I", crc)


def png_fast(img: np.ndarray, *, level: int = 1) -> bytes:
    """PNG bytes of a ``uint8`` or ``uint16`` image, every row ``sub``-filtered, deflated by ISA-L.

    The same images as :func:`png` (any PNG reader decodes them to the same pixels), made with far less
    CPU: the ``sub`` row filter (each byte minus the one a pixel to its left, PNG spec section 9.2) is
    one numpy subtraction over the whole image, and the deflate stream comes from Intel's ISA-L
    (``isal.isal_zlib``, which releases the GIL while it compresses) instead of zlib. At 2448 x 2048
    the station's views take 0.04-0.14 CPU-s each instead of 0.16-0.55 s (libpng, zlib level 1,
    ``sub``), and are 2-5 % smaller (docs/speed.md). One ``IDAT`` chunk; no ancillary chunks.

    Parameters
    ----------
    img : (h, w), (h, w, 3) or (h, w, 4) uint8 or uint16 ndarray
        Grey, RGB or RGBA (channel order R, G, B[, A]). ``bool`` is written as 0 / 255 grey.
    level : int
        ISA-L level, one of :data:`PNG_FAST_LEVELS` (0-3; 0 fastest, about 10 % larger).

    Returns
    -------
    bytes
        A complete PNG file; 16-bit input gives a 16-bit PNG (samples big-endian, as the format has them).

    Raises
    ------
    ValueError
        Wrong dtype, shape or level.
    """
    a = _png_pixels(img)
    if int(level) not in PNG_FAST_LEVELS:
        raise ValueError(f"png_fast level must be {PNG_FAST_LEVELS.start}-{PNG_FAST_LEVELS.stop - 1}, got {level}")
    h, w = a.shape[:2]
    channels = 1 if a.ndim == 2 else a.shape[2]
    bpp = channels * a.itemsize  # bytes per pixel: the sub filter's distance
    raw = np.ascontiguousarray(a, dtype=">u2" if a.itemsize == 2 else np.uint8).view(np.uint8).reshape(h, w * bpp)
    rows = np.empty((h, 1 + w * bpp), np.uint8)
    rows[:, 0] = 1  # filter type 1: sub
    rows[:, 1 : 1 + bpp] = raw[:, :bpp]
    np.subtract(raw[:, bpp:], raw[:, :-bpp], out=rows[:, 1 + bpp :])  # modulo 256, as the filter is defined
    colour = _PNG_COLOUR[channels]
    header = struct.pack(">IIBBBBB", w, h, 8 * a.itemsize, colour, 0, 0, 0)
    idat = isal_zlib.compress(rows, int(level))
    # the image data is copied once, by the join (a copy holds the GIL; the CRC releases it)
    return b"".join([b"\x89PNG\r\n\x1a\n", _png_chunk(b"IHDR", header), struct.pack(">I", len(idat)), b"IDAT",
                     idat, struct.pack(">I", zlib.crc32(idat, zlib.crc32(b"IDAT"))), _png_chunk(b"IEND", b"")])


def npy(arr: np.ndarray) -> bytes:
    """``.npy`` file bytes of ``arr`` (``np.load(io.BytesIO(b))`` reads it back).

    Object arrays are refused (they would need pickle to load).
    """
    a = np.asarray(arr)
    if a.dtype == object:
        raise ValueError("npy refuses object arrays (they cannot be loaded without pickle)")
    bio = io.BytesIO()
    np.save(bio, a, allow_pickle=False)
    return bio.getvalue()


def gif(frames, *, duration_ms: int = 200, loop: int = 0) -> bytes:
    """Animated GIF bytes of a sequence of ``uint8`` frames.

    Parameters
    ----------
    frames : (k, h, w) or (k, h, w, 3) uint8 ndarray, or a sequence of such frames
        Grey frames are stored with a grey palette; RGB frames are quantised to
        an adaptive 256-colour palette each.
    duration_ms : int
        Display time of each frame in milliseconds (GIF resolution is 10 ms).
    loop : int
        Number of loops, 0 = forever.

    Raises
    ------
    ValueError
        No frames, frames of different shapes, non-uint8 data, bad timing.
    """
    a = np.asarray(frames)
    if a.dtype != np.uint8:
        raise ValueError(f"gif needs uint8 frames, got dtype {a.dtype}")
    if not (a.ndim == 3 or (a.ndim == 4 and a.shape[3] == 3)) or min(a.shape[:3]) < 1:
        raise ValueError(f"gif needs (k, h, w) or (k, h, w, 3) frames with k >= 1, got shape {a.shape}")
    if int(duration_ms) < 10:
        raise ValueError(f"gif duration_ms must be >= 10, got {duration_ms}")
    if int(loop) < 0:
        raise ValueError(f"gif loop must be >= 0, got {loop}")
    images = [Image.fromarray(np.ascontiguousarray(f)) for f in a]
    if a.ndim == 4:
        images = [im.quantize(256, method=Image.Quantize.MEDIANCUT) for im in images]
    bio = io.BytesIO()
    images[0].save(
        bio,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=int(duration_ms),
        loop=int(loop),
        optimize=False,
        disposal=1,
    )
    return bio.getvalue()


def write_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` so readers see the old file or the whole new one.

    The bytes go to a temporary file in the same folder, are flushed and
    fsynced, then renamed over ``path`` (atomic on POSIX); the folder is
    fsynced so the rename survives a crash. Missing parent folders are created.

    Returns
    -------
    Path
        The written path.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"write_atomic needs bytes, got {type(data).__name__}")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes 0600; artifacts are meant to be read
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(target.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return target
