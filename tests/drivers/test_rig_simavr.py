"""A capture with the real LED-controller firmware in simavr and the simulated camera.

The serial driver talks to the firmware image over a pty; the simulated
camera asks the controller (``STATE``) what it shows before every frame, and
the harness decodes the firmware's output pins, so the test sees what the
LEDs really did at each step.
"""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.normals import solve
from drivers.lights import SerialLightController, simavr
from server.profiles import parse_profile
from server.station_factory import build_rig

pytestmark = [pytest.mark.timeout(180), pytest.mark.usefixtures("simavr_tools")]

PROFILE = """
name = "ring8-simavr"
[lights]
kind = "serial"
port = "unused"
channels = [0, 3, 6, 9, 12, 15, 18, 21]
level = 255
[imager]
kind = "simulated"
size = [96, 96]
bits = 12
[geometry]
model = "near"
ring = { n = 8, radius_mm = 60, height_mm = 0 }
working_distance_mm = 100
pixel_size_mm = 0.146
[sequence]
settle_ms = 0
dark_frame = true
ambient_frame = false
[simulation]
noise_sigma = 0.001
"""


def test_capture_with_firmware_in_simavr(tmp_path):
    prof = parse_profile(PROFILE)
    with simavr.FirmwareSim(tmp_path / "leds") as sim:
        lights = SerialLightController(str(sim.link), timeout=0.5)
        rig = build_rig(prof, lights=lights)
        pins = []

        def progress(done, total):
            if done > 1:  # after each light step the firmware's pins show exactly that LED
                want = [0] * 28
                want[prof.channels[done - 2]] = 255
                pins.append(sim.levels(sim.wait_for(lambda s: sim.levels(s) == want, 5.0)))

        with rig:
            stack = rig.capture(progress=progress)
            off = sim.wait_for(lambda s: not any(sim.levels(s)), 5.0)
            gt = rig.imager.ground_truth()["normals"]
        assert len(pins) == 8 and not any(sim.levels(off))
        assert stack.k == 8 and stack.shape == (96, 96) and stack.dark is not None
        n = solve(stack, "l2").normals
        err = np.degrees(np.arccos(np.clip(np.sum(n * gt, axis=-1), -1, 1)))
        assert err.mean() < 2.0
