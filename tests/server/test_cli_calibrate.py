"""``relief calibrate chrome|svd`` on the uw-psm copies: files written, numbers printed, clear errors."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from algorithms.calibrate import angular_errors_deg
from algorithms.lights import load_lights_txt
from server.cli import app

DATA = Path(__file__).resolve().parents[1] / "data" / "uw-psm"
runner = CliRunner()


def test_calibrate_chrome_writes_lights(tmp_path):
    out = tmp_path / "cal" / "lights.txt"
    res = runner.invoke(app, ["calibrate", "chrome", str(DATA / "chrome"), "--out", str(out),
                              "--compare", str(DATA / "lights_reference.txt")])
    assert res.exit_code == 0, res.output
    assert "wrote 12 light directions" in res.output
    assert "vs reference: mean 2.7" in res.output
    lights = load_lights_txt(out, k=12)
    ref = load_lights_txt(DATA / "lights_reference.txt")
    assert angular_errors_deg(lights.directions, ref.directions).mean() <= 3.0
    # the mask's own circle instead of the images' limb
    res = runner.invoke(app, ["calibrate", "chrome", str(DATA / "chrome"), "--out", str(out), "--mask-circle",
                              "--compare", str(DATA / "lights_reference.txt")])
    assert res.exit_code == 0, res.output
    assert "(mask circle;" in res.output and "vs reference: mean 3.05" in res.output
    # the written file is a valid lights.txt for the object stack
    res = runner.invoke(app, ["calibrate", "svd", str(DATA / "buddha"), "--out", str(tmp_path / "svd.txt"),
                              "--resolve", "reference", "--reference", str(out)])
    assert res.exit_code == 0, res.output


def test_calibrate_svd_states_the_ambiguity(tmp_path):
    out = tmp_path / "svd.txt"
    res = runner.invoke(app, ["calibrate", "svd", str(DATA / "buddha"), "--out", str(out),
                              "--resolve", "albedo", "--reference", str(DATA / "lights_reference.txt")])
    assert res.exit_code == 0, res.output
    assert "ambiguity: none left: uniform albedo assumed" in res.output
    lights = load_lights_txt(out, k=12)
    assert lights.intensities.max() == 1.0 and lights.intensities.min() < 1.0  # relative intensities kept


def test_calibrate_errors_exit_non_zero_with_reason(tmp_path):
    res = runner.invoke(app, ["calibrate", "chrome", str(DATA / "buddha"), "--out", str(tmp_path / "x.txt")])
    assert res.exit_code == 2 and "not a disc" in res.output
    res = runner.invoke(app, ["calibrate", "svd", str(DATA / "buddha"), "--out", str(tmp_path / "x.txt")])
    assert res.exit_code == 2 and "equal-intensity assumption does not determine" in res.output
    res = runner.invoke(app, ["calibrate", "svd", str(DATA / "buddha"), "--out", str(tmp_path / "x.txt"), "--resolve", "magic"])
    assert res.exit_code == 2 and "resolve must be" in res.output
    res = runner.invoke(app, ["calibrate", "chrome", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.txt")])
    assert res.exit_code == 2 and "not a folder" in res.output
    no_mask = tmp_path / "chrome"
    shutil.copytree(DATA / "chrome", no_mask)
    (no_mask / "mask.png").unlink()
    res = runner.invoke(app, ["calibrate", "chrome", str(no_mask), "--out", str(tmp_path / "x.txt")])
    assert res.exit_code == 2 and "no sphere mask" in res.output
    assert not (tmp_path / "x.txt").exists()
    (tmp_path / "file").write_text("not a folder")
    res = runner.invoke(app, ["calibrate", "chrome", str(DATA / "chrome"), "--out", str(tmp_path / "file" / "x.txt")])
    assert res.exit_code == 2 and "cannot write" in res.output, res.output  # not an OSError traceback (exit 1)


def test_relief_console_script_runs_calibrate(tmp_path):
    out = tmp_path / "lights.txt"
    proc = subprocess.run([sys.executable, "-m", "server.cli", "calibrate", "chrome", str(DATA / "chrome"), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "sphere centre (253.74, 146.61) px, radius 118.88 px (limb in the images" in proc.stderr
    assert np.isclose(np.linalg.norm(load_lights_txt(out).directions, axis=1), 1).all()
