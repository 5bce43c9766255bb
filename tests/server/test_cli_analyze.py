"""``relief render`` + ``relief analyze`` as a user runs them (subprocess, real files)."""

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
    expected = ["normal-robust.png", "normal-robust.npy", "sobel-robust.png", "curvature-robust.png", "albedo.png",
                "depth-robust.npy", "depth-robust.png", "relief-robust.png", "stack.gif", "report.json"]
    for name in expected:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    rgb = cv2.imread(str(out / "normal-robust.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (160, 160, 3) and rgb.dtype == np.uint8
    assert (out / "stack.gif").read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    report = json.loads((out / "report.json").read_text())
    assert report["method"] == "robust"
    assert report["inputs"]["frames"] == 24 and report["inputs"]["light_model"] == "near"
    for key in ("load", "solve", "pipeline"):
        assert isinstance(report["timings"][key], float) and report["timings"][key] >= 0
    normals = np.load(out / "normal-robust.npy")
    gt = np.load(carton_dir / "normals_gt.npy")
    # noise-free, specular-free, shadow-free near-field render + near-field model: < 0.5 deg
    err = angular_error_deg(normals, gt, np.ones(gt.shape[:2], bool))
    assert err.mean() < 0.5, err.mean()
    depth = np.load(out / "depth-robust.npy")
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
    proc = relief("analyze", str(d), "--out", str(tmp_path / "out"), check=False)
    assert proc.returncode == 2
    assert needle in proc.stderr
    named = {"empty": "data", "count": "lights.txt", "corrupt": "02.png", "size": "03.png"}[setup]
    assert named in proc.stderr
    assert not (tmp_path / "out").exists()


def test_analyze_rejects_bad_options(carton_dir, tmp_path):
    proc = relief("analyze", str(carton_dir), "--out", str(tmp_path / "o"), "-m", "nope", check=False)
    assert proc.returncode == 2 and "unknown normal method" in proc.stderr
    proc = relief("analyze", str(carton_dir), "--out", str(tmp_path / "o"), "-p", "shadow=1", check=False)
    assert proc.returncode == 2 and "METHOD.NAME=VALUE" in proc.stderr
    for args, needle in ((["-m", "l2", "-p", "l2.nope=1"], "l2 takes no parameter(s) ['nope']"),
                         (["-m", "l2", "-p", "l2.min_observations=2"], "min_observations must be an integer >= 3"),
                         (["--foil", "--foil-method", "nope"], "unknown foil method 'nope'")):
        proc = relief("analyze", str(carton_dir), "--out", str(tmp_path / "o"), *args, check=False)
        assert proc.returncode == 2 and needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not (tmp_path / "o").exists()


def test_analyze_and_render_report_an_unwritable_output(carton_dir, tmp_path):
    (tmp_path / "file").write_text("not a folder")
    for args in (["analyze", str(carton_dir), "--no-depth", "--no-gif"], ["render", "sphere", "--size", "32"]):
        proc = relief(*args, "--out", str(tmp_path / "file" / "out"), check=False)
        assert proc.returncode == 2 and "cannot write to" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_help_explains_every_command():
    proc = relief("--help")
    for cmd in ("analyze", "render"):
        assert cmd in proc.stdout
    proc = relief("analyze", "--help")
    assert "--foil" in proc.stdout and "--method" in proc.stdout
