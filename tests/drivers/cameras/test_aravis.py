"""Aravis adapter against Aravis' fake GigE Vision camera on 127.0.0.1 (``arv-fake-gv-camera-0.8``).

The fake camera runs in a fixture (one per test module, behind the machine-wide
lock of :class:`~drivers.cameras.aravis_fake.FakeGigECamera`, killed at the
end). Without PyGObject / the Aravis typelib / aravis-tools these tests skip
naming the packages (fail in CI, where ``.ci/run`` installs them); the
pixel-conversion tests run everywhere.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from algorithms.stack import load_stack
from drivers.cameras.aravis import (AravisCamera, CameraLost, StreamStalled, aravis_missing,
                                    mono_to_unit_float)
from drivers.cameras.aravis_fake import FakeGigECamera, fake_mono8, fake_tool_missing
from drivers.cameras.base import Imager
from drivers.errors import DeviceNotFound, NotSupported
from drivers.lights.simulated import SimulatedLightController
from drivers.rig import CaptureError
from server.cli import app
from server.profiles import load_profile, parse_profile
from server.station_factory import build_rig
from tests.system import require

pytestmark = pytest.mark.timeout(180)

PROFILE = "quad4-gige-simulated"
STRIPS = [24, 25, 26, 27]
ROI = (768, 768, 512, 512)  # 512 x 512 of the fake's 2048 x 2048 sensor, as the profile reads
runner = CliRunner()
#: what .ci/run installs for these tests (README)
ARAVIS_DEBIAN = "aravis-tools gir1.2-aravis-0.8 libgirepository1.0-dev libcairo2-dev pkg-config; PyPI pygobject<3.51"


@pytest.fixture(scope="module")
def fake():
    require(aravis_missing() or fake_tool_missing(), ARAVIS_DEBIAN)
    cam = FakeGigECamera()  # serial GV01: the device id the shipped profile names
    cam.start()
    yield cam
    cam.stop()


@pytest.fixture
def camera(fake):
    fake.start()  # a test that killed it gets it back
    yield fake


def _profile(**sequence):
    text = load_profile(PROFILE).text
    for key, value in sequence.items():
        text = re.sub(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
    return parse_profile(text)


def _spy(rig):
    """Record, for every grab, the controller's levels at trigger time and the frame."""
    grabs = []
    real = rig.imager.grab

    def grab(timeout):
        levels = rig.lights.state()
        frame = real(timeout)
        grabs.append((levels, frame))
        return frame

    rig.imager.grab = grab
    return grabs


# -- pixel conversion (no camera needed) -----------------------------------------
def test_mono_formats_become_linear_unit_float():
    full = {"Mono8": 255, "Mono12": 4095, "Mono16": 65535}
    for fmt, top in full.items():
        dtype = np.uint8 if fmt == "Mono8" else np.dtype("<u2")
        raw = np.array([[0, 1, top // 2], [top - 1, top, 7]], dtype)
        out = mono_to_unit_float(raw.tobytes(), fmt, 3, 2)
        assert out.dtype == np.float32 and out.shape == (2, 3)
        np.testing.assert_allclose(out, raw / top, rtol=0, atol=1e-7)
        assert out[1, 1] == 1.0 and out[0, 0] == 0.0
    with pytest.raises(ValueError, match="Mono12 buffer holds values up to 4096"):
        mono_to_unit_float(np.array([4096, 0], "<u2").tobytes(), "Mono12", 2, 1)
    with pytest.raises(ValueError, match="needs 8 bytes, the buffer has 6"):
        mono_to_unit_float(bytes(6), "Mono16", 2, 2)
    with pytest.raises(ValueError, match="Mono10"):
        mono_to_unit_float(bytes(4), "Mono10", 2, 2)


def test_bad_settings_are_refused_before_any_device_is_touched():
    with pytest.raises(ValueError, match="pixel_format"):
        AravisCamera("x", pixel_format="RGB8")
    with pytest.raises(ValueError, match="needs trigger_pulse"):
        AravisCamera("x", trigger="line1")
    with pytest.raises(ValueError, match="packet_size"):
        AravisCamera("x", packet_size=100)
    with pytest.raises(ValueError, match="exposure must be > 0"):
        AravisCamera("x", exposure_us=0)
    assert isinstance(AravisCamera("x"), Imager)


def test_without_pygobject_the_adapter_imports_and_names_the_packages(monkeypatch):
    import sys

    import drivers.cameras.aravis as mod

    monkeypatch.setattr(mod, "_MODULE", None)
    monkeypatch.setitem(sys.modules, "gi", None)  # import gi -> ImportError
    why = mod.aravis_missing()
    assert "gir1.2-aravis-0.8" in why and "pip install -e '.[gige]'" in why and "libgirepository1.0-dev" in why
    with pytest.raises(mod.AravisUnavailable, match="gir1.2-aravis-0.8"):
        AravisCamera("Aravis-Fake-GV01").open()
    with pytest.raises(mod.AravisUnavailable):
        mod.list_aravis_devices()


# -- the fake camera -------------------------------------------------------------
def test_discovery_lists_the_fake_camera(camera):
    r = runner.invoke(app, ["devices", "--json", "--sane-timeout", "5"])
    assert r.exit_code == 0, r.output
    gige = json.loads(r.output)["gige"]
    ours = [d for d in gige if d["device_id"] == camera.device_id]
    assert ours and ours[0]["address"] == "127.0.0.1" and ours[0]["protocol"] == "GigEVision"
    r = runner.invoke(app, ["devices", "--json", "--sane-timeout", "5", "--profile", PROFILE])
    assert r.exit_code == 0, r.output
    imager = json.loads(r.output)["rig"]["devices"][1]
    assert imager["healthy"] and imager["identity"]["kind"] == "aravis"
    assert imager["identity"]["device_id"] == "Aravis-Fake-GV01" and imager["identity"]["packet_size"] == 8000
    with pytest.raises(DeviceNotFound, match="no such camera; found: .*Aravis-Fake-GV01"):
        AravisCamera("Aravis-Fake-NOPE").open()


def test_capture_sequence_frames_in_light_order_with_their_exposure(camera):
    rig = build_rig(PROFILE, lights=SimulatedLightController(keepalive=False))
    grabs = _spy(rig)
    with rig:
        stack = rig.capture()
        assert not any(rig.lights.state())
    exposures = [5.0, 10.0, 20.0, 40.0]
    assert stack.meta["exposure_ms"] == exposures and stack.meta["imager"]["kind"] == "aravis"
    assert len(grabs) == 5  # dark + 4 lights
    ids = [f.index for _, f in grabs]
    assert ids == sorted(ids) and len(set(ids)) == 5 and all(f.meta["dropped"] == 0 for _, f in grabs)
    for i, (levels, frame) in enumerate(grabs[1:]):
        lit = [ch for ch, v in enumerate(levels) if v > 0]
        assert lit == [STRIPS[i]] and frame.meta["shot"] == i
        assert frame.exposure_ms == exposures[i]
        # the fake renders its ramp scaled by the exposure it was given for this very frame
        np.testing.assert_array_equal(np.round(frame.data * 255), fake_mono8(frame.index, exposures[i] * 1000))
    levels, dark = grabs[0]
    assert not any(levels) and dark.meta["shot"] == "dark"
    for i, (_, frame) in enumerate(grabs[1:]):
        want = np.maximum(frame.data - dark.data, 0) * (exposures[0] / exposures[i])
        np.testing.assert_allclose(stack.frames[i], want, atol=1e-6)


def test_configure_checks_values_before_storing_them(camera):
    cam = AravisCamera(camera.device_id, roi=ROI)
    assert cam.info().shape == (512, 512)
    cam.open()
    try:
        assert cam.info().shape == (512, 512)
        for bad in ({"exposure_ms": 0}, {"exposure_ms": float("nan")}, {"gain": -1.0},
                    {"roi": (0, 0, 0, 4)}, {"roi": (-1, 0, 4, 4)}, {"roi": (0, 0, 4)}):
            with pytest.raises(ValueError):
                cam.configure(**bad)
        with pytest.raises(ValueError, match="outside the camera's 0.01..10000 ms"):
            cam.configure(exposure_ms=20000.0)
        with pytest.raises(NotSupported, match="only has GainRaw"):
            cam.configure(gain=2.0)
        cam.configure(exposure_ms=12.5, roi=(2, 1, 8, 6))
        f = cam.grab(5)
        assert f.shape == (6, 8) and f.exposure_ms == 12.5 and cam.info().shape == (6, 8)
        assert f.meta["exposure_us"] == 12500.0 and f.gain == 1.0
    finally:
        cam.close()


def test_relief_capture_writes_the_gige_dataset(camera, tmp_path):
    r = runner.invoke(app, ["capture", "--profile", PROFILE, "--out", str(tmp_path / "part")])
    assert r.exit_code == 0, r.output
    stack = load_stack(tmp_path / "part")
    assert stack.k == 4 and stack.shape[:2] == (512, 512)
    meta = json.loads((tmp_path / "part" / "meta.json").read_text())
    assert meta["exposure_ms"] == [5.0, 10.0, 20.0, 40.0] and meta["imager"]["kind"] == "aravis"
    assert meta["imager"]["device_id"] == "Aravis-Fake-GV01"


def test_bit_depth_mono16_and_unsupported_mono12(camera):
    """Mono16 is negotiated with the camera; Mono12, which the fake lacks, is refused by name.

    The Mono16 pixel conversion itself is checked on synthetic buffers
    (``test_mono_formats_become_linear_unit_float``): the fake camera's first
    Mono16 trigger after a format change is lost often enough to make a grab
    here flaky (a known gap, see docs/rig.md).
    """
    cam = AravisCamera(camera.device_id, pixel_format="Mono16", exposure_us=5000, roi=ROI)
    cam.open()
    try:
        assert cam.info().bits == 16
    finally:
        cam.close()
    with pytest.raises(NotSupported, match="Mono12 not offered; the camera has .*Mono8.*Mono16"):
        AravisCamera(camera.device_id, pixel_format="Mono12").open()


def test_stalled_stream_is_a_typed_capture_error_and_the_rig_recovers(camera):
    # retries: loopback GigE drops packets when the machine is loaded; the stall below outlasts them all
    rig = build_rig(_profile(grab_timeout_s=0.5, retries=3), lights=SimulatedLightController(keepalive=False))

    def stall(done, total):
        if done == 2:  # dark + light 0 delivered: the camera now waits for a trigger that never comes
            rig.imager.set_feature("TriggerSource", "Line0")

    with rig:
        with pytest.raises(CaptureError) as err:
            rig.capture(progress=stall)
        e = err.value
        assert isinstance(e.cause, StreamStalled) and e.kind == "imager" and e.light_index == 1
        assert e.step == "light 1 (channel 25): grab" and "no frame within 0.5 s" in str(e)
        assert e.lights_off and not any(rig.lights.state()) and rig.state == "fault"
        stack = rig.capture()  # reopened: the trigger is configured again
        assert stack.k == 4 and rig.state == "idle"


def test_camera_killed_mid_sequence_lights_off_then_reconnects(camera):
    rig = build_rig(PROFILE, lights=SimulatedLightController(keepalive=False))

    def pull_cable(done, total):
        if done == 3:
            camera.kill()

    with rig:
        with pytest.raises(CaptureError) as err:
            rig.capture(progress=pull_cable)
        e = err.value
        assert isinstance(e.cause, CameraLost) and e.kind == "imager" and e.light_index == 2
        assert e.step == "light 2 (channel 26): configure imager"  # its new exposure could not be set
        assert e.lights_off and not any(rig.lights.state()) and rig.state == "fault"
        with pytest.raises(CaptureError) as err:
            rig.capture()  # still gone: the reopen says so
        assert err.value.step == "open imager" and isinstance(err.value.cause, DeviceNotFound)
        assert err.value.lights_off and "could not be switched off" not in str(err.value)
        camera.start()
        stack = rig.capture()
        assert stack.k == 4 and rig.state == "idle"
        assert all(d.healthy for d in rig.devices())


def test_line1_trigger_needs_the_input_and_pulses_once_per_frame(camera, tmp_path):
    with pytest.raises(NotSupported, match="needs trigger source Line1; the camera has Line0, Software"):
        AravisCamera(camera.device_id, trigger="line1", trigger_pulse=lambda ms: None).open()
    # A fake camera whose trigger input is called Line1. It has no wire, so the test's "wire" carries
    # each pulse of the LED controller's trigger output to the camera as a TriggerSoftware command.
    xml = re.sub(r'<EnumEntry Name="Line0"( NameSpace="Standard")?>(\s*)<Value>0</Value>',
                 r'<EnumEntry Name="Line1"\1>\2<Value>1</Value>', camera.genicam_xml())
    (tmp_path / "line1.xml").write_text(xml)
    camera.stop()
    wired = FakeGigECamera(genicam=tmp_path / "line1.xml").start()
    try:
        lights = SimulatedLightController(keepalive=False)
        cams: list[AravisCamera] = []
        pulses = []

        def wire(pulse_ms):
            lights.trigger(pulse_ms)
            pulses.append((pulse_ms, [ch for ch, v in enumerate(lights.state()) if v > 0]))
            cams[0].execute("TriggerSoftware")

        cams.append(AravisCamera(wired.device_id, trigger="line1", trigger_pulse=wire, pulse_ms=2, roi=ROI))
        rig = build_rig(PROFILE, lights=lights, imager=cams[0])
        attempts = []
        real_grab = cams[0].grab
        cams[0].grab = lambda timeout: attempts.append(timeout) or real_grab(timeout)
        with rig:
            stack = rig.capture()
            stats = lights.stats()
        assert stack.k == 4 and stack.meta["imager"]["trigger"] == "line1"
        # one pulse per grab (dark + 4 lights; more only if the rig retried a grab on this busy host),
        # each while exactly the step's light was on, counted by the controller's firmware
        assert len(attempts) >= 5 and len(pulses) == len(attempts) == stats["trig"]
        assert all(ms == 2 for ms, _ in pulses)
        lit = [tuple(on) for _, on in pulses]
        steps = [on for i, on in enumerate(lit) if i == 0 or on != lit[i - 1]]
        assert steps == [()] + [(ch,) for ch in STRIPS]  # dark, then each strip alone, in light order
    finally:
        wired.stop()
