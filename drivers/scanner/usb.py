"""USB discovery, identity and reset of the scanner through pyusb.

SANE names a USB scanner by bus position (``genesys:libusb:001:004``), which
changes when it is replugged; the station identifies it by ``vid:pid`` and
serial number instead, and can reset a wedged scanner (the modified CCD
scanner of the report sometimes needs a USB reset after its backlight is
switched off mid-calibration).

pyusb needs a libusb backend; without one (or without USB at all, as in CI)
:func:`list_usb_devices` returns an empty list and the rest raise
``NotSupported``. ``usb.core.USBError`` is wrapped keeping ``errno``; EBUSY
becomes ``DeviceBusy``, EACCES/EPERM a ``DriverError`` saying so.
"""

from __future__ import annotations

import errno as _errno
from dataclasses import asdict, dataclass

from drivers.errors import DeviceBusy, DeviceNotFound, DriverError, NotSupported

__all__ = ["UsbIdentity", "list_usb_devices", "find_usb_device", "reset_usb_device", "sane_usb_name"]

#: USB interface class of imaging devices (scanners, still cameras)
USB_CLASS_IMAGE = 6
USB_CLASS_VENDOR = 0xFF


@dataclass(frozen=True)
class UsbIdentity:
    """A USB device: ``vid:pid`` plus position and strings (``None`` when unreadable)."""

    vid: int
    pid: int
    bus: int
    address: int
    serial: str | None = None
    manufacturer: str | None = None
    product: str | None = None

    @property
    def usb_id(self) -> str:
        return f"{self.vid:04x}:{self.pid:04x}"

    def as_dict(self) -> dict:
        return dict(asdict(self), usb_id=self.usb_id)


def _wrap(exc: Exception, what: str, device: str | None = None) -> DriverError:
    code = getattr(exc, "errno", None)
    if code == _errno.EBUSY:
        return DeviceBusy(f"{what}: device in use", device=device, errno=code)
    if code in (_errno.EACCES, _errno.EPERM):
        return DriverError(f"{what}: permission denied (udev rule for the scanner missing?)", device=device,
                           errno=code)
    if code in (_errno.ENODEV, _errno.ENOENT):
        return DeviceNotFound(f"{what}: device gone", device=device, errno=code)
    return DriverError(f"{what}: {exc}", device=device, errno=code)


def _usb():
    try:
        import usb.core
        import usb.util
    except ImportError as exc:  # pyusb is a declared dependency; a broken install says so
        raise NotSupported(f"pyusb is not importable: {exc}") from None
    return usb


def _string(usb, dev, index) -> str | None:
    if not index:
        return None
    try:
        return usb.util.get_string(dev, index)
    except Exception:  # strings need permissions the station may not have; identity stays usable
        return None


def _identity(usb, dev) -> UsbIdentity:
    return UsbIdentity(int(dev.idVendor), int(dev.idProduct), int(dev.bus or 0), int(dev.address or 0),
                       _string(usb, dev, dev.iSerialNumber), _string(usb, dev, dev.iManufacturer),
                       _string(usb, dev, dev.iProduct))


def _iter(usb):
    try:
        return list(usb.core.find(find_all=True))
    except usb.core.NoBackendError:
        return None


def list_usb_devices(*, imaging_only: bool = False) -> list[UsbIdentity]:
    """Every USB device (or only imaging / vendor-class ones), sorted by bus and address.

    Returns an empty list when no libusb backend is available.
    """
    usb = _usb()
    devs = _iter(usb)
    if devs is None:
        return []
    out = []
    for dev in devs:
        if imaging_only:
            classes = {dev.bDeviceClass}
            try:
                classes |= {intf.bInterfaceClass for cfg in dev for intf in cfg}
            except Exception:  # descriptors unreadable: judge by the device class alone
                pass
            if not classes & {USB_CLASS_IMAGE, USB_CLASS_VENDOR}:
                continue
        out.append(_identity(usb, dev))
    return sorted(out, key=lambda d: (d.bus, d.address))


def find_usb_device(vid: int, pid: int, serial: str | None = None):
    """The pyusb device with ``vid:pid`` (and ``serial`` when given).

    Raises
    ------
    NotSupported
        No libusb backend.
    DeviceNotFound
        No such device plugged in.
    """
    usb = _usb()
    devs = _iter(usb)
    if devs is None:
        raise NotSupported("no libusb backend for pyusb (install libusb-1.0)")
    for dev in devs:
        if dev.idVendor == vid and dev.idProduct == pid and (serial is None or _string(usb, dev, dev.iSerialNumber) == serial):
            return dev
    want = f"{vid:04x}:{pid:04x}" + (f" serial {serial}" if serial else "")
    raise DeviceNotFound(f"no USB device {want}")


def reset_usb_device(vid: int, pid: int, serial: str | None = None) -> UsbIdentity:
    """USB-reset the device (re-enumerates it); returns its identity before the reset."""
    usb = _usb()
    dev = find_usb_device(vid, pid, serial)
    ident = _identity(usb, dev)
    try:
        dev.reset()
    except usb.core.USBError as exc:
        raise _wrap(exc, "USB reset", ident.usb_id) from exc
    return ident


def sane_usb_name(backend: str, ident: UsbIdentity) -> str:
    """The SANE device name of a USB scanner for ``backend`` (``genesys:libusb:001:004``)."""
    return f"{backend}:libusb:{ident.bus:03d}:{ident.address:03d}"
