"""A cached copy of OPC UA's standard address space, so that the server starts in a fraction of a second.

``asyncua.Server.init()`` fills the standard namespace (about 20,000 nodes)
from generated code on every start: 3-8 s of CPU on this 2-core machine,
most of the OPC UA server's start-up. Given a shelf file, asyncua fills it
once and afterwards loads nodes from it lazily ("intended for slow
devices ... to greatly improve start up time", its docstring). The shelf
depends only on the asyncua and Python versions, not on the station, so it
lives in the user's cache (like pip's or numba's), one folder per version:

    $RELIEF_CACHE_DIR or $XDG_CACHE_HOME/relief or ~/.cache/relief
        opcua-standard-<asyncua version>-py<major>.<minor>/standard.*

A new folder is built in a temporary sibling and renamed into place when
asyncua has written the whole shelf, so a reader never sees a partial one
and two daemons building at once both succeed (the second rename loses and
its copy is removed). Where the cache cannot be written the server starts
without it, with a warning.

asyncua tests for an existing shelf by the file ``<path>`` or
``<path>.db``; Python's portable ``dbm.dumb`` (the only dbm module of some
Python builds, this one's included) writes ``<path>.dat`` / ``.dir``
instead, so an empty ``<path>`` marks a complete ``dbm.dumb`` shelf
(``dbm.whichdb`` recognises the ``.dat`` / ``.dir`` pair before it reads
``<path>`` itself).
"""

from __future__ import annotations

import logging
import os
import shutil
import sys
import tempfile
from contextlib import asynccontextmanager
from pathlib import Path

__all__ = ["cache_root", "shelf_folder", "standard_address_space"]

log = logging.getLogger("relief.opcua")

SHELF = "standard"


def cache_root() -> Path:
    """The user's Relief cache folder (``$RELIEF_CACHE_DIR``, else ``$XDG_CACHE_HOME/relief``, else ``~/.cache/relief``)."""
    if os.environ.get("RELIEF_CACHE_DIR"):
        return Path(os.environ["RELIEF_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "relief"


def shelf_folder(asyncua_version: str) -> Path:
    """The folder of the shelf for one asyncua version and this Python."""
    return cache_root() / f"opcua-standard-{asyncua_version}-py{sys.version_info[0]}.{sys.version_info[1]}"


def _complete(folder: Path) -> bool:
    base = folder / SHELF
    return base.is_file() or base.with_suffix(".db").is_file()


@asynccontextmanager
async def standard_address_space(asyncua_version: str):
    """Yield the shelf path to pass to ``Server.init`` (``None``: no cache), and publish a new shelf afterwards.

    Use as ``async with standard_address_space(v) as shelf: await server.init(shelf)``.
    The shelf is published only when the block succeeds.
    """
    folder = shelf_folder(asyncua_version)
    if _complete(folder):
        yield folder / SHELF
        return
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    except OSError as exc:
        log.warning("OPC UA: no cache of the standard address space (%s): every start fills it, 3-8 s", exc)
        yield None
        return
    try:
        yield tmp / SHELF
        _publish(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _publish(tmp: Path, folder: Path) -> None:
    """Rename the shelf asyncua wrote in ``tmp`` into place as ``folder`` (a failure only costs the cache)."""
    if not _complete(tmp) and tmp.joinpath(SHELF + ".dat").is_file():
        tmp.joinpath(SHELF).touch()  # dbm.dumb: mark the shelf complete (module docstring)
    if not _complete(tmp):
        log.warning("OPC UA: asyncua wrote no shelf of the standard address space in %s", tmp)
        return
    try:
        os.rename(tmp, folder)
        log.info("OPC UA: standard address space cached in %s", folder)
    except OSError as exc:  # another daemon published it first, or the cache is full
        if not _complete(folder):
            log.warning("OPC UA: could not cache the standard address space in %s (%s)", folder, exc)
