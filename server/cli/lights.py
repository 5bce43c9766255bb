"""``relief lights``: manual test of the LED controller (identify, on, off, sweep).

``--port`` is a serial device path or pyserial URL, or ``sim`` for the
in-process simulated controller. The driver switches everything off when the
command ends, so ``on`` holds the light for ``--hold`` seconds first (the
keep-alive stops the firmware watchdog from switching it off meanwhile).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from typing import Optional

import typer

from drivers.errors import DriverError
from drivers.lights import SerialLightController, open_controller
from drivers.lights.base import RING_CHANNELS
from server.cli._app import app
from server.cli._common import fail

lights_app = typer.Typer(help="Test the LED controller: identify, on N [LEVEL], off, sweep.", no_args_is_help=True)
app.add_typer(lights_app, name="lights")


def _controller(ctx: typer.Context) -> SerialLightController:
    opts = ctx.obj
    if opts["serial_number"]:
        return SerialLightController(serial_number=opts["serial_number"], timeout=opts["timeout"])
    return open_controller(opts["port"], timeout=opts["timeout"])


def _run(ctx: typer.Context, action) -> None:
    try:
        with _controller(ctx) as c:
            action(c)
    except DriverError as exc:
        fail(f"light controller: {exc}", code=1)


@lights_app.callback()
def _options(
    ctx: typer.Context,
    port: str = typer.Option("sim", "--port", "-p", help="Serial port path or pyserial URL (e.g. /dev/ttyUSB0), or 'sim'."),
    serial_number: Optional[str] = typer.Option(None, "--serial-number", help="Find the port by its USB serial number instead."),
    timeout: float = typer.Option(0.5, "--timeout", min=0.01, help="Seconds to wait for each acknowledgement."),
):
    ctx.obj = {"port": port, "serial_number": serial_number, "timeout": timeout}


@lights_app.command()
def identify(ctx: typer.Context, as_json: bool = typer.Option(False, "--json", help="Print JSON.")):
    """Print the controller's firmware, channels, capabilities and serial number."""

    def act(c: SerialLightController) -> None:
        info = c.identify()
        if as_json:
            typer.echo(json.dumps(asdict(info)))
        else:
            typer.echo(f"firmware:     {info.firmware} (protocol {info.protocol})\n"
                       f"channels:     {info.channels} (ring 0..{len(RING_CHANNELS) - 1}, strips "
                       f"{len(RING_CHANNELS)}..{info.channels - 1})\n"
                       f"capabilities: {', '.join(info.capabilities)}\n"
                       f"watchdog:     {info.watchdog_ms} ms\n"
                       f"serial:       {info.serial}")

    _run(ctx, act)


@lights_app.command()
def on(
    ctx: typer.Context,
    channel: int = typer.Argument(..., help="Channel: 0..23 ring LEDs, 24..27 strips."),
    level: float = typer.Argument(1.0, help="Level 0..1."),
    hold: float = typer.Option(5.0, "--hold", min=0.0, max=86400.0,
                               help="Seconds to keep it on before the all-off at exit (at most a day)."),
):
    """Light one channel alone (all others off) for --hold seconds."""

    def act(c: SerialLightController) -> None:
        try:
            c.set_exclusive(channel, level)
        except ValueError as exc:
            fail(str(exc))
        held = c.state()
        typer.echo(f"channel {channel} at {held[channel]:.3f} ({round(held[channel] * 255)}/255)")
        time.sleep(hold)

    _run(ctx, act)


@lights_app.command()
def off(ctx: typer.Context):
    """Switch every channel off."""

    def act(c: SerialLightController) -> None:
        c.all_off()
        lit = [i for i, v in enumerate(c.state()) if v]
        typer.echo("all off" if not lit else f"still lit: {lit}")

    _run(ctx, act)


@lights_app.command()
def sweep(
    ctx: typer.Context,
    level: float = typer.Option(1.0, "--level", help="Level 0..1 of each channel."),
    dwell: float = typer.Option(0.3, "--dwell", min=0.0, max=60.0, help="Seconds per channel (at most 60)."),
):
    """Light each channel alone in turn, and check the controller holds exactly that."""

    def act(c: SerialLightController) -> None:
        bad = []
        for ch in range(c.channels):
            t0 = time.perf_counter()
            try:
                c.set_exclusive(ch, level)
            except ValueError as exc:
                fail(str(exc))
            rtt_ms = (time.perf_counter() - t0) * 1000
            held = c.state()
            ok = all((v > 0) == (i == ch) for i, v in enumerate(held)) or level == 0
            bad += [] if ok else [ch]
            typer.echo(f"channel {ch:2d}: {'ok' if ok else 'MISMATCH ' + str(held)}  ack {rtt_ms:.1f} ms")
            time.sleep(dwell)
        c.all_off()
        if bad:
            fail(f"controller state did not match on channels {bad}", code=1)

    _run(ctx, act)
