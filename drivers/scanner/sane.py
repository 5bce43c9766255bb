"""Flatbed-scanner acquisition through SANE's ``scanimage`` command.

One :meth:`SaneScanner.grab` is one scan of the configured area: the rig
switches the LED strips, then asks for a scan, once per light. ``scanimage``
is run as a child process (so a wedged backend can be killed at the grab
timeout) with ``--format=pnm`` and the scan options:

``--mode`` (Gray/Color), ``--depth`` (8/16), ``--resolution`` (dpi), and the
area ``-l -t -x -y`` in mm computed from the pixel ROI ``(x, y, w, h)`` at
that resolution (``mm = px * 25.4 / dpi``, rounded outwards; the result is
cropped to exactly ``w x h`` pixels). Extra backend options are passed as
``--name=value``.

SANE status failures become typed errors: ``Device busy`` -> ``DeviceBusy``,
an unknown device -> ``DeviceNotFound``, a child that outlives the timeout ->
``DeviceTimeout``, every other status (jammed, I/O error, cover open, ...) ->
:class:`ScannerError` with the status text.

``SANE_CONFIG_DIR`` and the rest of the environment are passed through (the
tests point it at a private ``dll.conf`` that enables the ``test`` backend).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import time

import numpy as np

from drivers.cameras.base import Cue, Frame, ImagerInfo, crop_roi, to_unit_float
from drivers.errors import DeviceBusy, DeviceNotFound, DeviceTimeout, DriverError

__all__ = ["SaneScanner", "ScannerError", "list_sane_devices", "parse_pnm"]

MM_PER_INCH = 25.4


class ScannerError(DriverError):
    """The scanner reported a SANE failure status (``status`` holds its text)."""

    def __init__(self, message: str, *, status: str | None = None, device: str | None = None):
        self.status = status
        super().__init__(message, device=device)


def parse_pnm(data: bytes) -> np.ndarray:
    """Decode binary PGM (P5) or PPM (P6), 8 or 16 bit (big-endian), to uint8/uint16.

    Raises
    ------
    ScannerError
        Not a binary PNM, or truncated pixel data.
    """
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        m = re.compile(rb"\s*(#[^\n]*\n\s*)*([^\s#]+)").match(data, pos)
        if m is None:
            raise ScannerError("scanner output is not a PNM image (bad header)")
        tokens.append(m.group(2))
        pos = m.end()
    magic, w, h, maxval = tokens[0], int(tokens[1]), int(tokens[2]), int(tokens[3])
    if magic not in (b"P5", b"P6"):
        raise ScannerError(f"scanner output is PNM {magic!r}, expected binary P5/P6")
    pos += 1  # the single whitespace byte after maxval
    channels = 3 if magic == b"P6" else 1
    dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
    n = w * h * channels
    if len(data) - pos < n * dtype.itemsize:
        raise ScannerError(f"scan truncated: {len(data) - pos} of {n * dtype.itemsize} bytes")
    arr = np.frombuffer(data, dtype, n, pos).reshape((h, w, channels) if channels == 3 else (h, w))
    out = arr.astype(np.uint16 if maxval > 255 else np.uint8)
    if maxval not in (255, 65535):  # rescale odd maxvals to full range
        out = (out.astype(np.float64) * ((65535 if maxval > 255 else 255) / maxval)).round().astype(out.dtype)
    return out


def _scanimage(exe: str | None) -> str:
    path = shutil.which(exe or "scanimage")
    if path is None:
        raise DeviceNotFound("scanimage not found (install Debian's sane-utils)")
    return path


def list_sane_devices(*, scanimage: str | None = None, timeout: float = 20.0) -> list[dict]:
    """``scanimage -L`` as ``[{"name", "vendor", "model", "type"}]`` (empty when none); ``timeout`` in s, > 0."""
    if not timeout > 0:
        raise ValueError(f"timeout must be > 0 s, got {timeout}")
    exe = _scanimage(scanimage)
    try:
        out = subprocess.run([exe, "-f", "%d\t%v\t%m\t%t\n"], capture_output=True, text=True,
                             timeout=timeout, env=os.environ.copy()).stdout
    except subprocess.TimeoutExpired:
        raise DeviceTimeout(f"scanimage -L did not finish within {timeout:g} s") from None
    devices = []
    for line in out.splitlines():
        parts = line.split("\t")
        if len(parts) == 4:
            devices.append(dict(zip(("name", "vendor", "model", "type"), parts)))
    return devices


#: seconds ``scanimage`` may take to exit after it reported a failed scan (``sane_start`` / ``sane_read``)
#: before it is killed: SANE's ``test`` backend hangs in its clean-up after an injected read error about one
#: scan in twenty, and a real backend can too; the scan has failed either way
FAILED_SCAN_GRACE_S = 1.0


def _run_scan(cmd: list[str], timeout: float, device: str) -> tuple[int, bytes, bytes]:
    """``(returncode, stdout, stderr)`` of one ``scanimage`` scan.

    A scan that reported its failure on stderr and has not exited :data:`FAILED_SCAN_GRACE_S` later is
    killed, and its stderr (the failure) is returned with return code -9.

    Raises
    ------
    DeviceTimeout
        The scan did not finish within ``timeout`` seconds (the process is killed).
    """
    deadline = time.monotonic() + timeout
    failed_at = None
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=os.environ.copy())
    while True:
        now = time.monotonic()
        try:
            out, err = proc.communicate(timeout=max(0.0, min(0.2, deadline - now)))
            return proc.returncode, out, err
        except subprocess.TimeoutExpired as exc:
            reported = exc.stderr is not None and re.search(rb"scanimage: sane_(start|read): ", exc.stderr)
            failed_at = failed_at if failed_at is not None or not reported else now
            hung = failed_at is not None and now - failed_at >= FAILED_SCAN_GRACE_S
            if hung or now >= deadline:
                proc.kill()
                out, err = proc.communicate()
                if hung:
                    return -9, out, err
                raise DeviceTimeout(f"scan did not finish within {timeout:g} s", device=device) from None


def _classify(stderr: str, device: str) -> DriverError:
    text = stderr.strip().splitlines()
    msg = next((ln.split(": ", 1)[-1] for ln in reversed(text) if ln.startswith("scanimage:")),
               text[-1] if text else "scanimage failed")
    low = msg.lower()
    if "device busy" in low:
        return DeviceBusy(msg, device=device)
    if "open of device" in low or "no sane devices" in low:
        return DeviceNotFound(msg, device=device)
    status = msg.split("sane_read: ", 1)[-1].split("sane_start: ", 1)[-1]
    return ScannerError(msg, status=status, device=device)


class SaneScanner:
    """A SANE scanner behind the :class:`~drivers.cameras.base.Imager` interface.

    Parameters
    ----------
    device : str, optional
        SANE device name (``"test"``, ``"genesys:libusb:001:004"``); default:
        the first device ``scanimage -L`` lists.
    resolution_dpi : int
        Scan resolution.
    mode : {"Gray", "Color"}
        Colour mode (Color frames are RGB ``(h, w, 3)``).
    bits : {8, 16}
        Sample depth.
    roi : (x, y, w, h)
        Area in pixels at ``resolution_dpi`` (x from the left, y from the top).
    options : dict
        Extra backend options, passed as ``--name=value``; the dict is live
        (changing it changes the next scan).
    scanimage : str, optional
        The ``scanimage`` executable (default from ``PATH``).
    """

    kind = "sane"

    def __init__(self, device: str | None = None, *, resolution_dpi: int = 200, mode: str = "Gray",
                 bits: int = 16, roi: tuple[int, int, int, int] = (0, 0, 800, 800),
                 options: dict | None = None, scanimage: str | None = None):
        if mode not in ("Gray", "Color"):
            raise ValueError(f"mode must be 'Gray' or 'Color', got {mode!r}")
        if bits not in (8, 16):
            raise ValueError(f"bits must be 8 or 16 for a scanner, got {bits}")
        if resolution_dpi <= 0:
            raise ValueError(f"resolution_dpi must be > 0, got {resolution_dpi}")
        self.device = device
        self.resolution_dpi = int(resolution_dpi)
        self.mode = mode
        self.bits = int(bits)
        self._roi = tuple(int(v) for v in roi)
        self.options: dict = dict(options or {})
        self._exe = scanimage
        self._exposure = 0.0
        self._count = 0
        self._open = False
        self.identity: dict = {}

    def open(self) -> None:
        exe = _scanimage(self._exe)
        found = list_sane_devices(scanimage=exe)
        if self.device is None:
            if not found:
                raise DeviceNotFound("no SANE scanner found (scanimage -L lists none)")
            self.device = found[0]["name"]
        match = [d for d in found if d["name"] == self.device or d["name"].split(":")[0] == self.device]
        self.identity = dict(match[0]) if match else {"name": self.device}
        self._exe = exe
        self._open = True

    def close(self) -> None:
        self._open = False

    def info(self) -> ImagerInfo:
        return ImagerInfo(self.kind, f"SANE {self.device or '(first device)'}",
                          dict(self.identity, resolution_dpi=self.resolution_dpi, mode=self.mode),
                          (self._roi[3], self._roi[2]), self.bits)

    def configure(self, *, exposure_ms: float | None = None, gain: float | None = None,
                  roi: tuple[int, int, int, int] | None = None) -> None:
        """ROI changes the scan area; exposure and gain are the scanner's own (recorded only)."""
        if exposure_ms is not None:
            self._exposure = float(exposure_ms)
        if roi is not None:
            self._roi = tuple(int(v) for v in roi)

    def cue(self, shot: Cue) -> None:
        """Nothing to flush: every scan starts after the light change."""

    def command(self) -> list[str]:
        """The ``scanimage`` command line of one scan."""
        x, y, w, h = self._roi
        mm = MM_PER_INCH / self.resolution_dpi
        cmd = [self._exe or "scanimage", "-d", str(self.device), "--format=pnm", "--mode", self.mode,
               "--depth", str(self.bits), "--resolution", str(self.resolution_dpi),
               "-l", f"{math.floor(x * mm * 1000) / 1000:g}", "-t", f"{math.floor(y * mm * 1000) / 1000:g}",
               "-x", f"{math.ceil(w * mm):g}", "-y", f"{math.ceil(h * mm):g}"]
        for k, v in self.options.items():
            v = ("yes" if v else "no") if isinstance(v, bool) else v
            cmd.append(f"--{k}={v}")
        return cmd

    def grab(self, timeout: float) -> Frame:
        if not self._open:
            raise DriverError("scanner is not open", device=str(self.device))
        returncode, out, err = _run_scan(self.command(), timeout, str(self.device))
        if returncode != 0:
            raise _classify(err.decode(errors="replace"), str(self.device))
        img = parse_pnm(out)
        x, y, w, h = self._roi
        if img.shape[0] < h or img.shape[1] < w:
            raise ScannerError(f"scan is {img.shape[1]}x{img.shape[0]} px, smaller than the {w}x{h} px asked",
                               device=str(self.device))
        data, bits = to_unit_float(crop_roi(img, (0, 0, w, h)))
        self._count += 1
        return Frame(np.ascontiguousarray(data), time.time(), bits, self._exposure, 1.0, self._count,
                     {"scan_px": [img.shape[1], img.shape[0]], "resolution_dpi": self.resolution_dpi})
