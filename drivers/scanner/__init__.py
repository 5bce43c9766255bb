"""The flatbed scanner: SANE acquisition (:mod:`.sane`) and USB identity / reset (:mod:`.usb`)."""

from drivers.scanner.sane import SaneScanner, ScannerError, list_sane_devices
from drivers.scanner.usb import UsbIdentity, list_usb_devices, reset_usb_device

__all__ = ["SaneScanner", "ScannerError", "list_sane_devices", "UsbIdentity", "list_usb_devices", "reset_usb_device"]
