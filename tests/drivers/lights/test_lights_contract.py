"""Driver contract: the same behaviour from the simulated controller and from the
serial driver talking to the real firmware in simavr (see conftest ``rig``).

"Observed" is what the outputs show: for simavr the LED state the harness
decodes from the firmware's pins (WS2812 bit timing, PWM registers), for the
simulated controller its firmware model's levels.
"""

from __future__ import annotations

import time

import pytest

from drivers.errors import DeviceBusy, DeviceDisconnected
from drivers.lights import LightController

OFF = [0] * 28


def only(channel: int, wire: int) -> list[int]:
    levels = list(OFF)
    levels[channel] = wire
    return levels


def test_identify(rig):
    with rig.make() as c:
        assert isinstance(c, LightController)
        info = c.identify()
        assert info.firmware == "relief-led 1.0.0"
        assert info.channels == c.channels == 28
        assert {"ring", "strips", "trigger", "watchdog"} <= set(info.capabilities)
        assert info.serial and info.protocol == 1
        assert info.watchdog_ms == 2000


def test_each_channel_in_turn_exactly_that_channel_at_that_level(rig):
    with rig.make() as c:
        rig.wait_observed(OFF)
        for ch in range(28):
            level = (ch + 1) / 28
            wire = round(level * 255)
            c.set_exclusive(ch, level)
            rig.wait_observed(only(ch, wire))
            assert c.state() == pytest.approx([v / 255 for v in only(ch, wire)], abs=1e-12)


def test_set_level_accumulates_and_all_off_clears(rig):
    with rig.make() as c:
        c.set_level(0, 1.0)
        c.set_level(24, 0.5)
        c.set_level(27, 1 / 255)
        c.set_level(23, 0.25)
        expected = list(OFF)
        expected[0], expected[24], expected[27], expected[23] = 255, 128, 1, 64
        rig.wait_observed(expected)
        assert [round(v * 255) for v in c.state()] == expected
        c.all_off()
        rig.wait_observed(OFF)
        assert c.state() == [0.0] * 28


def test_invalid_input_is_rejected_before_anything_changes(rig):
    with rig.make() as c:
        c.set_exclusive(2, 1.0)
        for bad in (lambda: c.set_exclusive(28, 1.0), lambda: c.set_exclusive(-1, 1.0),
                    lambda: c.set_level(1.0, 0.5), lambda: c.set_level(True, 0.5),
                    lambda: c.set_level(3, 1.01), lambda: c.set_level(3, -0.1),
                    lambda: c.set_level(3, float("nan")), lambda: c.set_exclusive(3, "1"),
                    lambda: c.trigger(0), lambda: c.trigger(1001), lambda: c.set_watchdog(10)):
            with pytest.raises(ValueError):
                bad()
        rig.wait_observed(only(2, 255))
        assert c.stats()["err"] == 0


def test_trigger_pulse(rig):
    with rig.make() as c:
        c.trigger(20)
        pulses = rig.trigger_pulses(count=1)
        assert len(pulses) == 1
        assert pulses[0] == pytest.approx(20.0, abs=1.0)  # simulated milliseconds
        time.sleep(0.05)
        c.trigger(5)
        assert rig.trigger_pulses(count=2)[-1] == pytest.approx(5.0, abs=1.0)
        assert c.stats()["trig"] == 2


def test_watchdog_switches_everything_off_after_silence(rig):
    with rig.make(keepalive=False, watchdog_ms=200) as c:
        assert c.info.watchdog_ms == 200
        c.set_exclusive(5, 1.0)
        c.set_level(26, 0.5)
        lit = only(5, 255)
        lit[26] = 128
        assert rig.observed() == lit or rig.wait_observed(lit)
        rig.wait_observed(OFF, timeout=5.0)  # nobody talks: the firmware switches off
        stats = c.stats()
        assert stats["wdt"] == 1
        assert c.state() == [0.0] * 28


def test_keepalive_holds_the_lights_past_the_watchdog(rig):
    # 500 ms watchdog, keep-alive every 125 ms: a 4x margin against scheduling hiccups
    # of a loaded 2-core CI machine, while still spanning four watchdog periods
    with rig.make(keepalive=True, watchdog_ms=500) as c:
        c.set_exclusive(3, 1.0)
        time.sleep(2.0)  # four watchdog periods with no command from the caller
        assert rig.observed() == only(3, 255)
        assert c.stats()["wdt"] == 0


def test_close_switches_everything_off(rig):
    c = rig.make()
    with c:
        c.set_exclusive(7, 1.0)
        rig.wait_observed(only(7, 255))
    assert not c.is_open
    rig.wait_observed(OFF)


def test_port_is_exclusive(rig):
    with rig.make(keepalive=False):
        with pytest.raises(DeviceBusy):
            rig.make(keepalive=False).open()


def test_corrupted_lines_are_retried_without_double_applying(rig):
    faults = ["pass",                          # ID on open
              "garble_command", "pass",        # ONLY: firmware sees a bad CRC, retry executes it
              "drop_reply", "pass",            # TRIG: ack lost, retry is answered from memory
              "garble_reply", "pass"]          # SET: ack damaged, retry answered from memory
    with rig.make(faults=faults, keepalive=False) as c:
        c.set_exclusive(4, 1.0)
        c.trigger(10)
        c.set_level(25, 0.5)
        expected = only(4, 255)
        expected[25] = 128
        rig.wait_observed(expected)
        assert len(rig.trigger_pulses(count=1)) == 1  # the retried TRIG did not pulse twice
        stats = c.stats()
        assert stats["exec"] == 5  # ID, ONLY, TRIG, SET, STAT: each once
        assert stats["dup"] == 2 and stats["crc"] == 1 and stats["trig"] == 1


def test_disconnect_mid_sequence_is_reported_and_reconnect_works(rig):
    c = rig.make(keepalive=False, timeout=0.3, retries=1)
    with c:
        c.set_exclusive(0, 1.0)
        rig.wait_observed(only(0, 255))
        with pytest.raises(DeviceDisconnected):
            for ch in range(1, 28):
                c.set_exclusive(ch, 1.0)
                if ch == 3:
                    rig.unplug()
        assert not c.is_open
        with pytest.raises(DeviceDisconnected, match="did not come back"):
            c.set_exclusive(5, 1.0)
        rig.replug()
        c.set_exclusive(6, 0.5)  # reconnects by path and identifies again
        assert c.is_open and c.info.firmware == "relief-led 1.0.0"
        rig.wait_observed(only(6, 128))
