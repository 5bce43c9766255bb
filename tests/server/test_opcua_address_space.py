"""The cache of OPC UA's standard address space (server.opcua.address_space), on real shelve files.

asyncua writes the shelf with :mod:`shelve` (``dbm.dumb`` here), as the
block below does; the end-to-end use is in ``test_opcua.py``.
"""

from __future__ import annotations

import asyncio
import logging
import shelve

import pytest

from server.opcua.address_space import shelf_folder, standard_address_space


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RELIEF_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


async def _start(version="9.9", write=True, fail=False):
    """What ``Server.init(shelf)`` does with the path: fill a shelf there when it is new."""
    async with standard_address_space(version) as shelf:
        if shelf is not None and write and not (shelf.is_file() or shelf.with_suffix(".dat").is_file()):
            with shelve.open(str(shelf)) as db:
                db["i=84"] = "Root"
        if fail:
            raise RuntimeError("init failed")
        return shelf


def _use(version="9.9", write=True, fail=False):
    return asyncio.run(_start(version, write, fail))


def test_first_start_builds_the_shelf_and_the_next_reads_it(cache):
    first = _use()
    folder = shelf_folder("9.9")
    assert first.parent != folder and not first.parent.exists()  # built aside, then renamed
    assert _use() == folder / "standard"
    with shelve.open(str(folder / "standard"), "r") as db:
        assert db["i=84"] == "Root"
    assert [p.name for p in cache.iterdir()] == [folder.name]  # no temporary folder left


def test_a_failed_start_publishes_nothing(cache):
    with pytest.raises(RuntimeError, match="init failed"):
        _use(fail=True)
    assert list(cache.iterdir()) == []


def test_no_shelf_written_publishes_nothing(cache, caplog):
    with caplog.at_level(logging.WARNING, "relief.opcua"):
        _use(write=False)
    assert list(cache.iterdir()) == [] and "wrote no shelf" in caplog.text


def test_unwritable_cache_starts_without_it(cache, caplog):
    cache.write_text("a file where the cache folder should be")
    with caplog.at_level(logging.WARNING, "relief.opcua"):
        assert _use() is None
    assert "no cache of the standard address space" in caplog.text


def test_two_builders_at_once_both_succeed(cache):
    async def main():
        async with standard_address_space("9.9") as mine:
            await _start()  # another daemon publishes first, while this one fills its own copy
            with shelve.open(str(mine)) as db:
                db["i=84"] = "Root"
        return mine

    mine = asyncio.run(main())
    assert not mine.parent.exists()
    assert [p.name for p in cache.iterdir()] == [shelf_folder("9.9").name]


def test_versions_do_not_share_a_shelf():
    _use("1.0")
    assert _use("1.0") == shelf_folder("1.0") / "standard"
    assert _use("2.0").parent != shelf_folder("2.0")  # a new version builds its own
