"""The rig end to end: relief capture -> relief analyze accuracy, sequence semantics, faults.

Devices are the project's own simulations: the simulated LED controller (the
real serial driver over an in-process firmware model, with its fault plan)
and the simulated camera rendering the synthetic carton.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from algorithms.stack import load_stack
from drivers.errors import DeviceDisconnected, DeviceTimeout
from drivers.lights.simulated import FaultPlan, SimulatedLightController
from drivers.rig import CaptureCancelled, CaptureError, Rig, SequenceConfig
from server.cli import app
from server.profiles import load_profile, parse_profile
from server.station_factory import build_rig

runner = CliRunner()

SMALL = """
name = "small-sim"
[lights]
kind = "simulated"
channels = [0, 1, 2, 3, 4, 5, 6, 7]
[imager]
kind = "simulated"
size = [96, 80]
bits = 12
[geometry]
model = "near"
ring = { n = 8, radius_mm = 60, height_mm = 0 }
working_distance_mm = 100
pixel_size_mm = 0.146
[sequence]
settle_ms = 0
dark_frame = true
ambient_frame = true
retries = 1
[simulation]
noise_sigma = 0.0
full_well = 0
"""


def _angles(n, gt):
    return np.degrees(np.arccos(np.clip(np.sum(n * gt, axis=-1), -1, 1)))


@pytest.mark.parametrize("profile, model", [("ring24-simulated", "near"), ("quad4-simulated", "near"),
                                            ("scanner4-simulated", "distant")])
def test_capture_then_analyze_matches_ground_truth(tmp_path, profile, model):
    data, out = tmp_path / "part", tmp_path / "res"
    r = runner.invoke(app, ["capture", "--profile", profile, "--out", str(data)])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    prof = load_profile(profile)
    assert summary["frames"] == prof.k and summary["shape"] == list(prof.imager.frame_shape())
    for name in ("meta.json", "profile.toml", "normals_gt.npy", "foil_gt.png", "00.png"):
        assert (data / name).is_file(), name
    assert (data / "profile.toml").read_text() == prof.text
    meta = json.loads((data / "meta.json").read_text())
    assert meta["profile"] == profile and meta["pixel_size_mm"] == prof.geometry.pixel_size_mm
    assert (data / "lights.txt").is_file() == (model == "distant")
    stack = load_stack(data)
    assert stack.lights.kind == model and stack.k == prof.k
    r = runner.invoke(app, ["analyze", str(data), "--out", str(out), "--no-gif", "--no-depth"])
    assert r.exit_code == 0, r.output
    normals = np.load(out / "normal-auto.npy")
    err = _angles(normals, np.load(data / "normals_gt.npy"))
    assert err.mean() < 1.5, f"{profile}: mean normal error {err.mean():.2f} deg"


def test_refuses_non_empty_out_and_bad_profile(tmp_path):
    (tmp_path / "x").write_text("keep")
    r = runner.invoke(app, ["capture", "--profile", "ring24-simulated", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "not an empty folder" in r.output
    r = runner.invoke(app, ["capture", "--profile", "nope", "--out", str(tmp_path / "n")])
    assert r.exit_code == 2 and "no profile named 'nope'" in r.output


def _rig(faults: FaultPlan | None = None, text: str = SMALL):
    prof = parse_profile(text)
    lights = SimulatedLightController(faults=faults, keepalive=False)
    return build_rig(prof, lights=lights), lights


def test_sequence_dark_ambient_exposure_and_meta():
    rig, lights = _rig()
    seen = []
    with rig:
        stack = rig.capture(progress=lambda d, t: seen.append((d, t, tuple(lights.state()))))
        assert not any(lights.state())  # lights off at the end
        lights.set_exclusive(3, 1.0)
        expected = rig.imager.radiance()
    assert [s[:2] for s in seen] == [(n, 10) for n in range(1, 11)]
    # step 1 dark: all off; step 2 ambient: all 8 on; then one light at a time, in channel order
    assert not any(seen[0][2]) and sum(v > 0 for v in seen[1][2]) == 8
    for i, s in enumerate(seen[2:]):
        assert [c for c, v in enumerate(s[2]) if v > 0] == [i]
    assert stack.k == 8 and stack.shape == (80, 96) and stack.dark is not None and stack.ambient is not None
    assert stack.meta["dark_subtracted"] and stack.meta["rig"] == "small-sim" and stack.pixel_size_mm == 0.146
    # the dark frame is the black level; subtracting it leaves the radiance
    cam = rig.imager
    assert np.allclose(stack.dark, cam.black_level, atol=1e-3)
    lit = expected < 0.95  # below saturation
    assert lit.mean() > 0.9 and np.allclose(stack.frames[3][lit], expected[lit], atol=2e-3)
    assert rig.state == "idle"


def test_per_light_exposure_is_normalised():
    text = SMALL.replace("retries = 1", "retries = 1\nexposure = [10, 5, 10, 10, 10, 10, 10, 10]")
    rig, _ = _rig(text=text)
    with rig:
        stack = rig.capture()
        rig.lights.set_exclusive(1, 1.0)
        expected = rig.imager.radiance()
    assert stack.meta["exposure_ms"][1] == 5.0
    lit = expected < 0.95
    assert np.allclose(stack.frames[1][lit], expected[lit], atol=3e-3)  # scaled back to 10 ms


def test_frames_are_final_as_they_land():
    """``landed(n)``: frames 0 .. n - 1 of the stack buffer hold their final values (dark-corrected, scaled
    to light 0's exposure) during the capture, in order."""
    text = SMALL.replace("retries = 1", "retries = 1\nexposure = [10, 5, 10, 10, 10, 10, 10, 20]")
    rig, _ = _rig(text=text)
    bufs, seen = [], []

    def landed(n):
        seen.append((n, bufs[0][n - 1].copy()))

    with rig:
        stack = rig.capture(stack_buffer=lambda shape: bufs.append(np.zeros(shape, np.float32)) or bufs[0],
                            landed=landed)
    assert stack.frames is bufs[0]
    assert [n for n, _ in seen] == list(range(1, 9))
    for n, frame in seen:
        assert np.array_equal(frame, stack.frames[n - 1])
    assert stack.frames.min() >= 0 and stack.meta["exposure_ms"][7] == 20.0


def test_camera_timeout_names_step_lights_off_and_recovers():
    rig, lights = _rig()
    with rig:
        rig.imager.inject("timeout", count=2)  # first grab and its one retry
        with pytest.raises(CaptureError) as ei:
            rig.capture()
        e = ei.value
        assert e.step == "dark: grab" and e.kind == "imager" and isinstance(e.cause, DeviceTimeout)
        assert e.lights_off and not any(lights.state()) and rig.state == "fault"
        assert not rig.devices()[1].healthy
        stack = rig.capture()  # usable again
        assert stack.k == 8 and rig.state == "idle" and all(d.healthy for d in rig.devices())


def test_one_transient_timeout_is_retried():
    rig, _ = _rig()
    with rig:
        rig.imager.inject("timeout", count=1)
        assert rig.capture().k == 8


def test_camera_unplugged_mid_sequence():
    rig, lights = _rig()
    with rig:
        with pytest.raises(CaptureError) as ei:
            rig.capture(progress=lambda d, t: d == 4 and rig.imager.inject("unplug"))
        assert ei.value.step == "light 2 (channel 2): grab" and ei.value.light_index == 2
        assert isinstance(ei.value.cause, DeviceDisconnected) and not any(lights.state())


def _lines_before_light(step_index: int) -> int:
    """Host lines the controller has seen when the sequence reaches light ``step_index``'s set."""
    rig, lights = _rig()
    marks = {}
    with rig:
        rig.capture(progress=lambda d, t: marks.setdefault(d, lights.sim.lines_seen))
    return marks[2 + step_index]  # after dark + ambient + lights before it


def test_light_nak_names_step_and_recovers():
    n = _lines_before_light(3)
    # every attempt (driver retries x rig retries) of SET for light 3 arrives damaged: the controller NAKs
    rig, lights = _rig(FaultPlan(script=["pass"] * n + ["garble_command"] * 8))
    with rig:
        with pytest.raises(CaptureError) as ei:
            rig.capture()
        e = ei.value
        assert e.step == "light 3 (channel 3): set lights" and e.kind == "lights" and e.light_index == 3
        assert "damaged" in str(e.cause) and e.lights_off
        assert not any(lights.state())
        assert rig.capture().k == 8


def test_controller_unplugged_mid_sequence_then_replugged():
    n = _lines_before_light(2)
    rig, lights = _rig(FaultPlan(unplug_after=n + 1))
    with rig:
        with pytest.raises(CaptureError) as ei:
            rig.capture()
        e = ei.value
        assert e.kind == "lights" and e.step.startswith("light 2 (channel 2)")
        assert isinstance(e.cause, DeviceDisconnected) and rig.state == "fault"
        assert not rig.devices()[0].healthy
        with pytest.raises(CaptureError, match="open lights"):
            rig.capture()  # still unplugged: reopening fails with a typed error
        lights.sim.replug()  # the board powers up with all lights off
        assert rig.capture().k == 8 and not any(lights.state())


def test_cancel_and_overall_timeout():
    import threading

    rig, lights = _rig()
    cancel = threading.Event()
    with rig:
        with pytest.raises(CaptureCancelled) as ei:
            rig.capture(cancel=cancel, progress=lambda d, t: d == 3 and cancel.set())
        assert ei.value.step.startswith("light 1") and not any(lights.state()) and rig.state == "idle"
    slow = SMALL.replace("settle_ms = 0", "settle_ms = 300").replace("retries = 1", "retries = 1\ntimeout_s = 0.5")
    rig, lights = _rig(text=slow)
    with rig:
        with pytest.raises(CaptureError, match="timeout_s = 0.5") as ei:
            rig.capture()
        assert not any(lights.state())


def test_light_test_and_devices():
    rig, lights = _rig()
    with rig:
        seen = []
        orig = lights.set_exclusive
        lights.set_exclusive = lambda c, l: (orig(c, l), seen.append(lights.state()[c]))
        assert rig.light_test(5, 128, 0.01) == {"light": 5, "channel": 5, "level": 128, "duration_s": 0.01}
        assert seen == [pytest.approx(128 / 255)] and not any(lights.state())
        assert rig.light_test(level=9, duration_s=0.01, light=2)["channel"] == 2
        assert rig.light_test(20, 9, 0.01)["light"] is None  # a controller channel no light of this rig uses
        with pytest.raises(ValueError, match="level"):
            rig.light_test(5, 300, 0.1)
        with pytest.raises(ValueError, match="exactly one"):
            rig.light_test(5, 10, 0.1, light=5)
        with pytest.raises(ValueError, match=r"light must be 0\.\.7"):
            rig.light_test(level=10, duration_s=0.1, light=8)
        with pytest.raises(ValueError, match=r"channel must be 0\.\.27"):
            rig.light_test(28, 10, 0.01)
        assert not any(lights.state())
        kinds = {d.kind: d for d in rig.devices()}
        assert kinds["lights"].healthy and kinds["lights"].identity["serial"] == "SIM-0001"
        assert kinds["imager"].identity["kind"] == "simulated"


def test_capture_of_a_calibration_target_then_the_part_again():
    rig, lights = _rig()
    with rig:
        part = rig.capture()
        card = rig.capture(target="flat")
        assert card.meta["target"] == "flat" and rig.imager.target == "part"
        # a white card shows what the light model predicts for n = +z (noise-free SMALL profile, 12 bit)
        ps = rig.geometry.pixel_vectors(np.array([40.0]), np.array([48.0]), (80, 96))[0, :, 2]
        assert card.frames[:, 40, 48] == pytest.approx(ps, abs=2e-3)
        sphere = rig.capture(target="chrome")
        assert sphere.frames[:, 0, 0].max() < 1e-3 and sphere.frames[:, 40, 48].max() < 0.1  # dark corner, mirror
        assert np.array_equal(rig.capture().frames, part.frames)  # the part is back, same renders
        with pytest.raises(ValueError, match="unknown target"):
            rig.imager.show_target("mirror")


def test_rig_rejects_mismatched_geometry():
    prof = parse_profile(SMALL)
    with pytest.raises(ValueError, match="8 lights, the sequence 3 channels"):
        Rig(SimulatedLightController(), None, prof.geometry.light_model(), SequenceConfig((0, 1, 2)))


def test_relief_devices_lists_sane_and_profile_health(tmp_path, sane_test_backend):
    prof = tmp_path / "small.toml"
    prof.write_text(SMALL)
    r = runner.invoke(app, ["devices", "--json", "--profile", str(prof)])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)
    assert [d["name"] for d in report["sane"]] == ["test:0"]
    assert isinstance(report["serial_ports"], list) and isinstance(report["usb"], list)
    kinds = {d["kind"]: d for d in report["rig"]["devices"]}
    assert kinds["lights"]["healthy"] and kinds["imager"]["healthy"]
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL.replace('kind = "simulated"\nchannels', 'kind = "serial"\nport = "/dev/nonexistent-relief"\nchannels'))
    r = runner.invoke(app, ["devices", "--json", "--profile", str(bad)])
    assert r.exit_code == 1
    report = json.loads(r.stdout)
    assert "open lights" in report["open_error"] and not report["rig"]["devices"][0]["healthy"]
    r = runner.invoke(app, ["devices", "--profiles"])
    from server.profiles import list_profiles

    assert r.exit_code == 0 and [ln.split("\t")[0] for ln in r.stdout.strip().splitlines()] == list_profiles()
    assert len(list_profiles()) == 8
    for bad_timeout in ("nan", "0", "-1"):
        r = runner.invoke(app, ["devices", "--sane-timeout", bad_timeout])
        assert r.exit_code == 2 and "--sane-timeout" in r.output, r.output
