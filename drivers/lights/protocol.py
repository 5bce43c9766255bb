"""Framing of the LED-controller serial protocol, host side (``firmware/PROTOCOL.md``).

Pure functions, no I/O: :func:`encode` builds a command line, :func:`decode`
checks and splits a reply line. Shared by the serial driver and by the
in-process simulated controller, so both speak exactly the same bytes.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from drivers.errors import ProtocolError

#: bytes of a command line before the ``\n`` (firmware ``PROTO_LINE_MAX``)
LINE_MAX = 48
#: bytes of a reply line including the ``\n`` (firmware ``PROTO_REPLY_MAX``)
REPLY_MAX = 128

_REPLY = re.compile(rb"^(-|\d{1,3}) (OK|ERR)(?: (.*))?\*([0-9A-Fa-f]{2})\r?\n$")


class FrameError(ProtocolError):
    """A reply line is not a valid frame (bad CRC, truncated, not ASCII): resend."""


def crc8(data: bytes) -> int:
    """CRC-8/SMBUS of ``data``: polynomial 0x07, init 0, not reflected.

    ``crc8(b"123456789") == 0xF4``.
    """
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def frame(text: str) -> bytes:
    """``text`` + ``*HH\\n`` with the CRC-8 of ``text`` (ASCII)."""
    raw = text.encode("ascii")
    return raw + b"*%02X\n" % crc8(raw)


def encode(seq: int, command: str) -> bytes:
    """Command line ``<seq> <command>*HH\\n``.

    Raises
    ------
    ValueError
        ``seq`` outside 0..255, non-printable characters, or the line would
        exceed :data:`LINE_MAX` bytes.
    """
    if not 0 <= seq <= 255:
        raise ValueError(f"sequence number must be 0..255, got {seq}")
    if not command or not all(0x20 <= ord(c) <= 0x7E for c in command):
        raise ValueError(f"command must be non-empty printable ASCII, got {command!r}")
    line = frame(f"{seq} {command}")
    if len(line) - 1 > LINE_MAX:
        raise ValueError(f"command line {line!r} longer than {LINE_MAX} bytes")
    return line


@dataclass(frozen=True)
class Reply:
    """One decoded reply line.

    Attributes
    ----------
    seq : int or None
        The command's sequence number; None for ``-`` (untrusted line).
    ok : bool
        ``OK`` (True) or ``ERR`` (False).
    words : tuple of str
        For OK: the reply body split on spaces (``("ONLY", "3", "255")``).
        For ERR: ``(code, reason words...)``.
    """

    seq: int | None
    ok: bool
    words: tuple[str, ...]

    @property
    def code(self) -> str | None:
        """Error code (``E_CRC``...) of an ERR reply, else None."""
        return None if self.ok or not self.words else self.words[0]

    @property
    def reason(self) -> str:
        """Error reason in words of an ERR reply, else ``""``."""
        return "" if self.ok else " ".join(self.words[1:])


def decode(line: bytes) -> Reply:
    """Check the CRC and split a reply line (with its ``\\n``).

    Raises
    ------
    FrameError
        Not a complete, well-formed line or wrong CRC.
    """
    m = _REPLY.match(line)
    if m is None:
        raise FrameError(f"malformed reply line {line[:REPLY_MAX]!r}")
    text = line[: line.rindex(b"*")]
    if crc8(text) != int(m.group(4), 16):
        raise FrameError(f"reply CRC mismatch in {line!r}")
    seq = None if m.group(1) == b"-" else int(m.group(1))
    if seq is not None and seq > 255:
        raise FrameError(f"reply sequence number out of range in {line!r}")
    body = (m.group(3) or b"").decode("ascii")
    return Reply(seq=seq, ok=m.group(2) == b"OK", words=tuple(body.split()))


def level_to_wire(level: float) -> int:
    """Level in [0, 1] to the wire's 0..255 (rounded to nearest).

    Raises
    ------
    ValueError
        Not a finite number in [0, 1].
    """
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not math.isfinite(level):
        raise ValueError(f"level must be a finite number in [0, 1], got {level!r}")
    if not 0.0 <= level <= 1.0:
        raise ValueError(f"level must be in [0, 1], got {level}")
    return int(round(level * 255))


def wire_to_level(value: int) -> float:
    """Wire level 0..255 to [0, 1]."""
    return value / 255.0


def parse_state(hexdigits: str, channels: int) -> list[int]:
    """``STATE`` payload (two hex digits per channel) to wire levels.

    Raises
    ------
    ProtocolError
        Wrong length or not hex.
    """
    if len(hexdigits) != 2 * channels or re.fullmatch(r"[0-9A-Fa-f]*", hexdigits) is None:
        raise ProtocolError(f"STATE payload {hexdigits!r} is not {channels} hex bytes")
    return list(bytes.fromhex(hexdigits))


def parse_fields(words: tuple[str, ...]) -> dict[str, str]:
    """``key=value`` words of an ID / STAT reply to a dict (other words ignored)."""
    return dict(w.split("=", 1) for w in words if "=" in w)
