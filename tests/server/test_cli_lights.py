"""``relief lights`` against the simulated controller and against the real
firmware image in simavr (over its pseudo-terminal)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from drivers.lights import simavr
from server.cli import app

runner = CliRunner()


def relief(*args: str):
    return runner.invoke(app, ["lights", *args])


def test_identify_simulated_json():
    res = relief("--port", "sim://RLC-9", "identify", "--json")
    assert res.exit_code == 0, res.output
    info = json.loads(res.output)
    assert info["firmware"] == "relief-led 1.0.0" and info["channels"] == 28 and info["serial"] == "RLC-9"


def test_bad_channel_and_missing_port_are_clear_errors(tmp_path):
    res = relief("--port", "sim", "on", "28", "--hold", "0")
    assert res.exit_code == 2 and "channel must be 0..27" in res.output
    res = relief("--port", str(tmp_path / "nope"), "identify")
    assert res.exit_code == 1 and "port does not exist" in res.output
    for args in (["on", "0", "1", "--hold", "inf"], ["on", "0", "1", "--hold", "nan"], ["sweep", "--dwell", "inf"]):
        res = relief("--port", "sim", *args)
        assert res.exit_code == 2 and "Invalid value for '--" in res.output, (args, res.output)


@pytest.mark.timeout(120)
@pytest.mark.usefixtures("simavr_tools")
def test_against_the_firmware_in_simavr(tmp_path):
    with simavr.FirmwareSim(tmp_path / "leds") as sim:
        port = str(sim.link)
        res = relief("--port", port, "identify")
        assert res.exit_code == 0, res.output
        assert "relief-led 1.0.0" in res.output and "serial:       RLC-0001" in res.output

        res = relief("--port", port, "on", "26", "0.5", "--hold", "0.2")
        assert res.exit_code == 0, res.output
        assert "channel 26 at 0.502 (128/255)" in res.output
        state = sim.wait_for(lambda s: s["strips"] == [0, 0, 0, 0])  # all off again at exit
        assert state["bad_bits"] == 0

        res = relief("--port", port, "sweep", "--dwell", "0")
        assert res.exit_code == 0, res.output
        assert res.output.count(": ok") == 28

        res = relief("--port", port, "off")
        assert res.exit_code == 0 and "all off" in res.output
