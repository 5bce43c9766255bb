"""The firmware image and the host tests build with `make -C firmware`, and the
host unit tests of the protocol parser pass (firmware/tests/test_protocol.cpp)."""

from __future__ import annotations

import subprocess

import pytest

from drivers.lights import simavr

pytestmark = pytest.mark.usefixtures("simavr_tools")


def test_make_builds_firmware_harness_and_runs_host_tests():
    out = simavr.build("all")  # make -C firmware (raises with make's output on failure)
    assert ", 0 failed" in out
    checks = int(out.split("test_protocol: ")[1].split(" checks")[0])
    assert checks > 250
    assert simavr.ELF.exists() and simavr.HARNESS.exists()
    assert (simavr.FIRMWARE_DIR / "build" / "led_controller.hex").exists()


def test_image_fits_an_atmega328p():
    simavr.build("firmware")
    out = subprocess.run(["avr-size", str(simavr.ELF)], capture_output=True, text=True, check=True).stdout
    text, data, bss = (int(v) for v in out.splitlines()[1].split()[:3])
    assert text + data <= 32 * 1024 - 2048  # flash, leaving room for a 2 KiB bootloader
    assert data + bss <= 2048 - 512         # SRAM, leaving 512 B of stack


def test_host_test_binary_fails_on_a_broken_parser(tmp_path):
    """The host tests can fail: build them against a parser whose CRC is wrong."""
    src = (simavr.FIRMWARE_DIR / "led_controller" / "protocol.c").read_text()
    broken = src.replace("(uint8_t)((crc << 1) ^ 0x07u)", "(uint8_t)((crc << 1) ^ 0x05u)")
    assert broken != src
    (tmp_path / "protocol.c").write_text(broken)
    (tmp_path / "protocol.h").write_text((simavr.FIRMWARE_DIR / "led_controller" / "protocol.h").read_text())
    exe = tmp_path / "t"
    subprocess.run(["g++", "-std=c++17", f"-I{tmp_path}", "-o", str(exe),
                    str(simavr.FIRMWARE_DIR / "tests" / "test_protocol.cpp"), "-x", "c", str(tmp_path / "protocol.c")],
                   check=True, capture_output=True)
    proc = subprocess.run([str(exe)], capture_output=True, text=True)
    assert proc.returncode == 1 and "CHECK(proto_crc8" in proc.stderr
