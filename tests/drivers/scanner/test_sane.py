"""The flatbed scanner against SANE's own ``test`` backend (scanimage + libsane).

A private ``SANE_CONFIG_DIR`` enables only ``test`` (dll.conf) with one
device (test.conf); the rig drives the simulated LED controller's strips.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.errors import DeviceNotFound
from drivers.lights import SimulatedLightController
from drivers.rig import CaptureError
from drivers.scanner.sane import SaneScanner, ScannerError, list_sane_devices, parse_pnm
from server.profiles import parse_profile
from server.station_factory import build_rig

pytestmark = pytest.mark.usefixtures("sane_test_backend")

PROFILE = """
name = "scanner4-sane-test"
[lights]
kind = "simulated"
channels = [24, 25, 26, 27]
[imager]
kind = "sane"
device = "test"
resolution_dpi = 100
mode = "Gray"
bits = 16
roi = [0, 0, 120, 80]
options = { test-picture = "Color pattern" }
[geometry]
model = "distant"
directions = [[0.866, 0.0, 0.5], [0.0, 0.866, 0.5], [-0.866, 0.0, 0.5], [0.0, -0.866, 0.5]]
pixel_size_mm = 0.254
[sequence]
settle_ms = 0
grab_timeout_s = 30  # scanimage is a child process: slow to start on a loaded machine
dark_frame = false
ambient_frame = false
retries = 0
"""


def test_discovery_lists_the_test_device():
    devs = list_sane_devices()
    assert [d["name"] for d in devs] == ["test:0"]
    assert devs[0]["model"] == "frontend-tester"


def test_four_light_scan_sequence():
    prof = parse_profile(PROFILE)
    lights = SimulatedLightController(keepalive=False)
    rig = build_rig(prof, lights=lights)
    lit = []
    with rig:
        stack = rig.capture(progress=lambda d, t: lit.append([c for c, v in enumerate(lights.state()) if v]))
        assert not any(lights.state())
    assert lit == [[24], [25], [26], [27]]
    assert stack.frames.shape == (4, 80, 120)
    assert stack.meta["bits"] == 16 and stack.meta["imager"]["kind"] == "sane"
    assert stack.frames.std() > 0.05  # the colour pattern, not a blank page
    assert stack.pixel_size_mm == 0.254 and stack.lights.k == 4


def test_injected_sane_error_mid_sequence_is_typed_and_lights_off():
    prof = parse_profile(PROFILE)
    lights = SimulatedLightController(keepalive=False)
    rig = build_rig(prof, lights=lights)
    scanner = rig.imager

    def jam_after_two(done, total):  # the third scan hits a paper jam in the backend
        if done == 2:
            scanner.options["read-return-value"] = "SANE_STATUS_JAMMED"

    with rig:
        with pytest.raises(CaptureError) as ei:
            rig.capture(progress=jam_after_two)
        e = ei.value
        assert e.step == "light 2 (channel 26): grab" and e.kind == "imager"
        assert isinstance(e.cause, ScannerError) and "jammed" in str(e.cause).lower()
        assert e.lights_off and not any(lights.state())
        del scanner.options["read-return-value"]
        assert rig.capture().k == 4  # usable again


def test_unknown_device_and_pnm_parsing():
    s = SaneScanner("nosuchbackend", resolution_dpi=100, roi=(0, 0, 10, 10))
    s.open()
    with pytest.raises(DeviceNotFound):
        s.grab(10)
    img = parse_pnm(b"P5\n# c\n3 2\n65535\n" + np.arange(6, dtype=">u2").tobytes())
    assert img.dtype == np.uint16 and img.tolist() == [[0, 1, 2], [3, 4, 5]]
    with pytest.raises(ScannerError, match="truncated"):
        parse_pnm(b"P5 3 2 255\n\x00\x01")


def test_scan_that_hangs_after_reporting_its_failure_gives_the_failure(tmp_path):
    """SANE's test backend hangs in its clean-up after an injected read error about one scan in twenty (and
    a real backend can); the driver must answer with the reported failure, not wait for the grab timeout.
    A shell script stands in for ``scanimage`` here, to make that hang happen every time."""
    fake = tmp_path / "scanimage"
    fake.write_text('#!/bin/sh\nif [ "$1" = "-f" ]; then printf "test\\tNoname\\tfrontend-tester\\tvirtual device\\n"; '
                    'exit 0; fi\necho "scanimage: sane_read: Document feeder jammed" >&2\nexec sleep 60\n')
    fake.chmod(0o755)
    s = SaneScanner("test", resolution_dpi=100, roi=(0, 0, 10, 10), scanimage=str(fake))
    s.open()
    with pytest.raises(ScannerError, match="jammed") as ei:
        s.grab(30)  # the script sleeps 60 s: a DeviceTimeout here would mean the driver waited it out
    assert ei.value.status == "Document feeder jammed"
