"""Small variants of the shipped ``ring24-simulated`` profile for tests (written to a tmp dir)."""

from __future__ import annotations

from pathlib import Path

from server.profiles import profile_dir


def small_profile(folder: Path, name: str = "ring24-test", *, size: int = 96, queue_size: int = 16,
                  workers: int = 1, lights_port: str | None = None, foil: bool = False) -> Path:
    """Write a copy of ring24-simulated with ``size`` x ``size`` frames; returns its path.

    ``foil`` is the profile's ``processing.foil`` default (tests that need
    foil results ask for them per request). ``lights_port`` switches the
    lights to the real serial driver on that port (a missing port makes the rig fail to open: a faulted station).
    """
    text = (Path(profile_dir()) / "ring24-simulated.toml").read_text()
    text = text.replace('name = "ring24-simulated"', f'name = "{name}"')
    text = text.replace("size = [512, 512]", f"size = [{size}, {size}]")
    text = text.replace("queue_size = 16", f"queue_size = {queue_size}")
    text = text.replace("workers = 2", f"workers = {workers}")
    text = text.replace("foil = true", f"foil = {str(foil).lower()}")
    if lights_port is not None:
        text = text.replace('[lights]\nkind = "simulated"', f'[lights]\nkind = "serial"\nport = "{lights_port}"')
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path
