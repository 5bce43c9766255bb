"""System (Debian) packages the tests need: a skip on a developer machine, a failure in CI.

A newcomer's ``make test`` passes before the Debian packages are installed,
skipping with a reason that names the package; ``.ci/run`` (``CI`` set)
installs them all, so there a missing one is a failure, never a silent skip.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
from pathlib import Path

import pytest

__all__ = ["AVR_DEBIAN", "require", "require_executable", "require_simavr", "small_disk"]

#: the Debian packages the firmware build and its simavr simulation need
AVR_DEBIAN = "gcc-avr avr-libc simavr libsimavr-dev libsimavrparts1 libelf-dev"


def require(missing: str | None, debian: str) -> None:
    """Skip (or, with ``CI`` set, fail) the calling test when ``missing`` says what is absent."""
    if missing is None:
        return
    message = f"{missing} (Debian: {debian})"
    if os.environ.get("CI"):
        pytest.fail(message + "; .ci/run should have installed it")
    pytest.skip(message)


def require_executable(name: str, debian: str, *candidates: str) -> str:
    """The path of executable ``name`` (or the first existing candidate path), else skip/fail."""
    found = shutil.which(name) or next((c for c in candidates if os.access(c, os.X_OK)), None)
    require(None if found else f"{name} not installed", debian)
    return found


def require_simavr() -> None:
    """Skip (or, in CI, fail) the calling test without the AVR toolchain and simavr."""
    from drivers.lights import simavr

    missing = simavr.missing_tools()
    require(None if missing is None else f"firmware simulation unavailable: {missing}", AVR_DEBIAN)


@pytest.fixture
def simavr_tools() -> None:
    """A fixture form of :func:`require_simavr` for ``pytest.mark.usefixtures("simavr_tools")``."""
    require_simavr()


@contextlib.contextmanager
def small_disk(folder: Path, size: str):
    """A tmpfs of ``size`` (``"3m"``) mounted on the new folder ``folder`` while the block runs (needs root:
    a skip on a developer machine, a failure in CI); lazily unmounted after it."""
    require(None if os.geteuid() == 0 else "mounting a small tmpfs needs root", "none (run as root, as CI does)")
    folder.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], check=True)
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)
