"""``relief render`` + ``relief analyze`` as a user runs them (subprocess, real files; error paths in process)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest


def relief(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "server.cli", *args], capture_output=True, text=True, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"relief {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def in_process(*args: str):
    """The same command in this process (error paths: no interpreter start-up per case on a loaded machine)."""
    from typer.testing import CliRunner

    from server.cli import app

    return CliRunner().invoke(app, list(args))


def angular_error_deg(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> np.ndarray:
    cos = np.clip(np.sum(a * b, axis=-1), -1, 1)
    return np.degrees(np.arccos(cos))[mask]


@pytest.fixture(scope="module")
def carton_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("carton")
    relief("render", "carton", "--out", str(d), "--size", "160", "--lights", "ring24", "--no-specular", "--no-shadows")
    return d


def test_render_writes_dataset_layout(carton_dir):
    frames = sorted(carton_dir.glob("[0-9][0-9].png"))
    assert len(frames) == 24
    img = cv2.imread(str(frames[0]), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16 and img.shape == (160, 160)
    gt = np.load(carton_dir / "normals_gt.npy")
    assert gt.shape == (160, 160, 3) and gt.dtype == np.float32
    meta = json.loads((carton_dir / "meta.json").read_text())
    assert meta["lights"]["kind"] == "near" and meta["pixel_size_mm"] == pytest.approx(0.05)


def test_analyze_writes_every_view_and_recovers_normals(carton_dir, tmp_path):
    out = tmp_path / "out"
    proc = relief("analyze", str(carton_dir), "--out", str(out))
    assert "wrote" in proc.stdout
    expected = ["normal-auto.png", "normal-auto.npy", "sobel-auto.png", "curvature-auto.png", "albedo.png",
                "depth-auto.npy", "depth-auto.png", "relief-auto.png", "stack.gif", "report.json"]
    for name in expected:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    rgb = cv2.imread(str(out / "normal-auto.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (160, 160, 3) and rgb.dtype == np.uint8
    assert (out / "stack.gif").read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    report = json.loads((out / "report.json").read_text())
    assert report["method"] == "auto"
    assert report["inputs"]["frames"] == 24 and report["inputs"]["light_model"] == "near"
    for key in ("load", "solve", "pipeline"):
        assert isinstance(report["timings"][key], float) and report["timings"][key] >= 0
    normals = np.load(out / "normal-auto.npy")
    gt = np.load(carton_dir / "normals_gt.npy")
    # noise-free, specular-free, shadow-free near-field render + near-field model: < 0.5 deg
    err = angular_error_deg(normals, gt, np.ones(gt.shape[:2], bool))
    assert err.mean() < 0.5, err.mean()
    depth = np.load(out / "depth-auto.npy")
    assert depth.shape == (160, 160) and np.isfinite(depth).all()


def test_analyze_with_lights_override_and_several_methods(carton_dir, tmp_path):
    # a distant approximation of the ring, written as a lights file: runs, and is worse than near-field
    from algorithms.stack import load_stack
    from algorithms.lights import DistantLights, save_lights_txt

    stack = load_stack(carton_dir)
    lights = tmp_path / "lights.txt"
    save_lights_txt(lights, DistantLights(stack.lights.mean_directions(stack.shape)))
    out = tmp_path / "out"
    relief("analyze", str(carton_dir), "--lights", str(lights), "--out", str(out), "--no-gif", "--no-depth",
           "-m", "l2", "-p", "l2.shadow_threshold=0.02")
    report = json.loads((out / "report.json").read_text())
    assert report["inputs"]["light_model"] == "distant"
    assert report["stats"]["l2"]["params"]["shadow_threshold"] == 0.02
    assert not (out / "stack.gif").exists() and not (out / "depth-l2.npy").exists()
    err = angular_error_deg(np.load(out / "normal-l2.npy"), np.load(carton_dir / "normals_gt.npy"), np.ones((160, 160), bool))
    assert err.mean() > 0.5  # near-field data, distant model: visibly worse


@pytest.mark.parametrize(
    "setup, needle",
    [
        ("empty", "no images"),
        ("count", "light vectors for"),
        ("corrupt", "cannot decode"),
        ("size", "image is"),
    ],
)
def test_analyze_bad_input_names_the_file(tmp_path, setup, needle):
    d = tmp_path / "data"
    d.mkdir()
    img = (np.random.default_rng(0).random((20, 30)) * 255).astype(np.uint8)
    if setup != "empty":
        for i in range(4):
            cv2.imwrite(str(d / f"{i:02d}.png"), img)
        (d / "lights.txt").write_text("0 0 1\n0.5 0 1\n0 0.5 1\n-0.5 0 1\n")
    if setup == "count":
        (d / "lights.txt").write_text("0 0 1\n0.5 0 1\n0 0.5 1\n")
    if setup == "corrupt":
        (d / "02.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    if setup == "size":
        cv2.imwrite(str(d / "03.png"), img[:10])
    res = in_process("analyze", str(d), "--out", str(tmp_path / "out"))
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit)  # a clean exit, no traceback
    assert needle in res.stderr
    named = {"empty": "data", "count": "lights.txt", "corrupt": "02.png", "size": "03.png"}[setup]
    assert named in res.stderr
    assert not (tmp_path / "out").exists()


def test_analyze_rejects_bad_options(carton_dir, tmp_path):
    for args, needle in ((["-m", "nope"], "unknown normal method"),
                         (["-p", "shadow=1"], "METHOD.NAME=VALUE"),
                         (["-m", "l2", "-p", "l2.nope=1"], "l2 takes no parameter(s) ['nope']"),
                         (["-m", "l2", "-p", "l2.min_observations=2"], "min_observations must be an integer >= 3"),
                         (["--foil", "--foil-method", "nope"], "unknown foil method 'nope'")):
        res = in_process("analyze", str(carton_dir), "--out", str(tmp_path / "o"), *args)
        assert res.exit_code == 2 and needle in res.stderr and isinstance(res.exception, SystemExit), res.stderr
    assert not (tmp_path / "o").exists()


def test_analyze_and_render_report_an_unwritable_output(carton_dir, tmp_path):
    (tmp_path / "file").write_text("not a folder")
    for args in (["analyze", str(carton_dir), "--no-depth", "--no-gif"], ["render", "sphere", "--size", "32"]):
        res = in_process(*args, "--out", str(tmp_path / "file" / "out"))
        assert res.exit_code == 2 and "cannot write to" in res.stderr and isinstance(res.exception, SystemExit), res.stderr


def test_help_explains_every_command():
    proc = relief("--help")
    for cmd in ("analyze", "render"):
        assert cmd in proc.stdout
    res = in_process("analyze", "--help")
    assert res.exit_code == 0 and "--foil" in res.stdout and "--method" in res.stdout


# --------------------------------------------------------------------------- layouts, loader warnings, --truth (issue #10)


@pytest.fixture(scope="module")
def two_models_dir(tmp_path_factory) -> Path:
    """A near-field ring24 carton over a wide field (38 mm, like issue #10's 800 px x 0.05 mm carton) whose folder
    also holds a lights.txt of the ring's directions seen from the image centre: two light models in one folder."""
    from algorithms.lights import DistantLights, save_lights_txt
    from algorithms.stack import load_stack

    d = tmp_path_factory.mktemp("two-models")
    relief("render", "carton", "--out", str(d), "--size", "96", "--pixel-size", "0.4", "--lights", "ring24")
    stack = load_stack(d)
    save_lights_txt(d / "lights.txt", DistantLights(stack.lights.mean_directions(stack.shape)))
    return d


def test_two_light_models_use_the_near_field_one_and_say_so(two_models_dir, tmp_path):
    proc = relief("analyze", str(two_models_dir), "--out", str(tmp_path / "a"), "--no-gif", "--no-depth")
    needle = "2 light models; using the near-field model from meta.json 'lights'"
    assert "warning:" in proc.stderr and needle in proc.stderr and "ignoring lights.txt (distant)" in proc.stderr
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert report["inputs"]["light_model"] == "near" and report["inputs"]["light_source"] == "meta.json 'lights'"
    assert any(needle in w for w in report["inputs"]["warnings"])
    truth = report["truth"]  # picked up from the folder's normals_gt.npy
    assert truth["source"].endswith("normals_gt.npy") and truth["pixels"] == 96 * 96
    near = truth["methods"]["auto"]["mean_deg"]
    assert near < 1.5, near
    assert "error against" in proc.stdout and "lights: near, from meta.json 'lights'" in proc.stdout
    # what lights.txt silently gave before: the distant approximation of the ring is far off, seen through
    # robust, which follows the light model (auto's converged lobe refit absorbs part of the model error since
    # issue #10's fifth session: 9.3 deg there, robust 18.0, l2 18.6)
    relief("analyze", str(two_models_dir), "--lights", str(two_models_dir / "lights.txt"), "--out", str(tmp_path / "b"),
           "--no-gif", "--no-depth", "--method", "robust")
    far = json.loads((tmp_path / "b" / "report.json").read_text())["truth"]["methods"]["robust"]["mean_deg"]
    assert far > 10 * near and far > 12, (near, far)


def test_unused_meta_json_key_is_a_warning_on_stderr_and_in_the_report(tmp_path):
    d = tmp_path / "s"
    relief("render", "sphere", "--out", str(d), "--size", "32", "--lights", "distant12")
    meta = json.loads((d / "meta.json").read_text())
    meta["pixel_size"] = 0.1  # a typo of pixel_size_mm
    (d / "meta.json").write_text(json.dumps(meta))
    proc = relief("analyze", str(d), "--out", str(tmp_path / "o"), "--no-gif", "--no-depth", "--no-auto-truth")
    assert "warning:" in proc.stderr and "'pixel_size' not used by the loader" in proc.stderr
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert any("'pixel_size'" in w for w in report["inputs"]["warnings"]) and "truth" not in report


@pytest.fixture(scope="module")
def diligent_render(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("dl") / "sphere"
    proc = relief("render", "sphere", "--out", str(d), "--size", "64", "--lights", "distant24", "--layout", "diligent")
    assert "diligent layout" in proc.stdout
    return d


def test_render_diligent_then_analyze_scores_as_in_memory(diligent_render, tmp_path):
    from algorithms import render as rnd
    from algorithms.pipeline import Options, run
    from algorithms.truth import NormalTruth

    d = diligent_render
    for name in ("filenames.txt", "light_directions.txt", "light_intensities.txt", "mask.png", "Normal_gt.mat",
                 "Normal_gt.png", "001.png", "024.png"):
        assert (d / name).is_file(), name
    proc = relief("analyze", str(d), "--out", str(tmp_path / "o"), "--no-gif", "--no-depth", "-m", "robust", "-m", "l2")
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert report["inputs"]["frames"] == 24 and report["inputs"]["layout"] == "diligent"  # Normal_gt.png: no frame
    assert report["inputs"]["light_source"] == "light_directions.txt" and report["inputs"]["warnings"] == []
    assert report["truth"]["source"].endswith("Normal_gt.mat") and proc.stderr.count("warning:") == 0
    scene = rnd.lambertian_sphere(64, rnd.rig_lights("distant24", (64, 64), 0.05))
    mem = run(scene.stack, Options(methods=("robust", "l2"), depth=False, gif=False),
              truth=NormalTruth(scene.normals, scene.stack.mask, "in memory")).report["truth"]
    assert mem["pixels"] == report["truth"]["pixels"]
    for m in ("robust", "l2"):
        for key in ("mean_deg", "median_deg", "p90_deg"):
            assert report["truth"]["methods"][m][key] == pytest.approx(mem["methods"][m][key], abs=0.02), (m, key)
    # the same truth as a 16-bit PNG and as .npy via --truth
    proc = relief("analyze", str(d), "--truth", str(d / "Normal_gt.png"), "--out", str(tmp_path / "p"),
                  "--no-gif", "--no-depth", "-m", "robust")
    png_err = json.loads((tmp_path / "p" / "report.json").read_text())["truth"]
    assert png_err["source"].endswith("Normal_gt.png")
    assert png_err["methods"]["robust"]["mean_deg"] == pytest.approx(mem["methods"]["robust"]["mean_deg"], abs=0.02)


@pytest.mark.parametrize("case, needle", [
    ("size", "truth normals are (63, 64), frames are (64, 64)"),
    ("nan", "NaN or infinite"),
    ("long", "neither unit normals nor zero"),
    ("format", "unsupported truth format"),
    ("missing", "truth normal file not found"),
])
def test_bad_truth_file_is_a_clear_error(diligent_render, tmp_path, case, needle):
    from scipy.io import loadmat

    n = loadmat(str(diligent_render / "Normal_gt.mat"))["Normal_gt"]
    path = tmp_path / "truth.npy"
    if case == "size":
        n = n[1:]
    elif case == "nan":
        n[30, 30, 0] = np.nan
    elif case == "long":
        n[30, 30] *= 3
    elif case == "format":
        path = tmp_path / "truth.csv"
    if case != "missing":
        np.save(path, n) if path.suffix == ".npy" else path.write_text("1,2,3\n")
    res = in_process("analyze", str(diligent_render), "--truth", str(path), "--out", str(tmp_path / "o"))
    assert res.exit_code == 2 and res.stderr.startswith("error: ") and needle in res.stderr, res.stderr
    assert path.name in res.stderr and isinstance(res.exception, SystemExit)  # a clean exit, no traceback
    assert not (tmp_path / "o").exists()


def test_render_diligent_refuses_a_near_field_rig(tmp_path):
    res = in_process("render", "sphere", "--out", str(tmp_path / "x"), "--size", "32", "--layout", "diligent")
    assert res.exit_code == 2 and "distant light directions only" in res.stderr and not (tmp_path / "x").exists()
    res = in_process("render", "sphere", "--out", str(tmp_path / "x"), "--size", "32", "--layout", "nope")
    assert res.exit_code == 2 and "relief or diligent" in res.stderr
