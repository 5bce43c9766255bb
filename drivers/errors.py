"""Typed errors raised by every driver (lights, cameras, scanner, rig).

One base, :class:`DriverError`, with narrow subclasses so callers (the rig,
the daemon's device status, the CLI) can react to the kind of failure: retry a
timeout, report a busy port, wait for a disconnected device to come back.
Transport exceptions (``serial.SerialException``, ``usb.core.USBError``,
``OSError``) are wrapped where they happen, keeping ``errno``.
"""

from __future__ import annotations


class DriverError(Exception):
    """Base of every error raised by ``drivers``.

    Parameters
    ----------
    message : str
        What went wrong, in plain words (shown to the operator).
    device : str, optional
        The device concerned (port path, URL, USB id), if known.
    errno : int, optional
        The operating-system error number of the wrapped exception, if any.
    """

    def __init__(self, message: str, *, device: str | None = None, errno: int | None = None):
        self.reason = message
        self.device = device
        self.errno = errno
        super().__init__(f"{device}: {message}" if device else message)


class DeviceNotFound(DriverError):
    """No device at the given path / URL / USB id / serial number."""


class DeviceBusy(DriverError):
    """The device is already opened (by this process or another one)."""


class DeviceTimeout(DriverError):
    """The device did not answer in time (after the allowed retries)."""


class DeviceDisconnected(DriverError):
    """The device went away while in use (unplugged, port closed, process died)."""


class ProtocolError(DriverError):
    """The device answered something the protocol does not allow, or refused a command.

    Parameters
    ----------
    message : str
        What went wrong.
    code : str, optional
        The device's error code (e.g. ``"E_RANGE"`` from an ``ERR`` reply).
    """

    def __init__(self, message: str, *, code: str | None = None, device: str | None = None,
                 errno: int | None = None):
        self.code = code
        super().__init__(message, device=device, errno=errno)


class NotSupported(DriverError):
    """The device (or its firmware version) does not offer the requested feature."""


__all__ = [
    "DriverError",
    "DeviceNotFound",
    "DeviceBusy",
    "DeviceTimeout",
    "DeviceDisconnected",
    "ProtocolError",
    "NotSupported",
]
