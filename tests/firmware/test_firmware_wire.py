"""Bytes on the serial line: the real firmware image in simavr, spoken to with
plain pyserial (no driver), as a person at a terminal or a foreign host would."""

from __future__ import annotations

import pytest
import serial

from drivers.lights import simavr
from drivers.lights.protocol import decode, frame

pytestmark = [pytest.mark.timeout(120), pytest.mark.usefixtures("simavr_tools")]


@pytest.fixture
def port(tmp_path):
    with simavr.FirmwareSim(tmp_path / "leds") as sim:
        with serial.Serial(str(sim.link), 115200, timeout=2) as ser:
            yield sim, ser


def ask(ser, raw: bytes) -> bytes:
    ser.write(raw)
    return ser.readline()


def test_typing_at_a_terminal(port):
    sim, ser = port
    # a person types a line with a made-up CRC; the reply tells the right one
    reply = ask(ser, b"1 only 24 255*00\r\n")
    r = decode(reply)
    assert r.seq is None and r.code == "E_CRC"
    crc = r.words[-1]
    assert ask(ser, b"1 only 24 255*" + crc.encode() + b"\r\n") == frame("1 OK ONLY 24 255")
    state = sim.wait_for(lambda s: s["strips"][0] == 255)
    assert state["ring"] == [[0, 0, 0]] * 24


def test_every_reply_is_framed_and_errors_change_nothing(port):
    sim, ser = port
    assert ask(ser, frame("5 SET 3 77")) == frame("5 OK SET 3 77")
    cases = {
        b"x" * 80 + b"\n": "E_LONG",
        b"5 SET 3 1\n": "E_FRAME",
        frame("5 SET 3 1")[:-4] + b"*ZZ\n": "E_FRAME",
        frame("6 SET 99 1"): "E_RANGE",
        frame("7 SET 3 300"): "E_RANGE",
        frame("8 SET 3"): "E_ARG",
        frame("9 BLINK 3"): "E_CMD",
        frame("10 TRIG 0"): "E_RANGE",
        frame("300 OFF"): "E_FRAME",
        b"\x00\xff\x13*00\n": "E_FRAME",
    }
    for raw, code in cases.items():
        r = decode(ask(ser, raw))
        assert not r.ok and r.code == code, (raw, r)
    state = sim.wait_for(lambda s: s["ring"][3] == [77, 77, 77])
    assert sim.levels(state) == [0, 0, 0, 77] + [0] * 24
    r = decode(ask(ser, frame("11 STAT")))
    assert "err=10" in r.words and "exec=2" in r.words


def test_ws2812_bit_timing_within_datasheet(port):
    sim, ser = port
    for ch in range(24):
        assert decode(ask(ser, frame(f"{ch} SET {ch} {ch * 11}"))).ok
    state = sim.wait_for(lambda s: s["ring"][23] == [253, 253, 253])
    assert [g for g, r, b in state["ring"]] == [ch * 11 for ch in range(24)]
    assert state["bad_bits"] == 0 and state["bad_frames"] == 0 and state["frames"] >= 25
