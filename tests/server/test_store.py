"""The SQLite job store: idempotency, queue limit, guarded transitions, recovery, retention."""

from __future__ import annotations

import sqlite3
import threading

import pytest

from server.store import IdempotencyConflict, JobStore, QueueFull, Refused, StoreError
from tests.system import small_disk


@pytest.fixture()
def store(tmp_path):
    s = JobStore(tmp_path)
    yield s
    s.close()


def _new(store, part="p1", **kw):
    return store.create(kind="inspection", part_id=part, options={"methods": ["l2"]}, **kw)


def test_wal_mode_and_round_trip(store):
    job, created = _new(store)
    assert created and job["state"] == "queued" and job["options"] == {"methods": ["l2"]}
    assert store.get(job["id"]) == job
    mode = sqlite3.connect(store.path).execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"
    assert store.integrity_check() == "ok"


def test_idempotency_same_body_same_job_other_body_conflict(store):
    a, ca = _new(store, idem_key="k1", idem_hash="h1")
    b, cb = _new(store, idem_key="k1", idem_hash="h1")
    assert ca and not cb and a["id"] == b["id"]
    with pytest.raises(IdempotencyConflict) as ei:
        _new(store, idem_key="k1", idem_hash="h2")
    assert ei.value.job_id == a["id"]
    assert store.counts()["queued"] == 1


def test_idempotent_create_is_race_free(store):
    ids, errors = [], []

    def go():
        try:
            ids.append(_new(store, idem_key="race", idem_hash="h")[0]["id"])
        except Exception as exc:  # pragma: no cover - would fail the test below
            errors.append(exc)

    threads = [threading.Thread(target=go) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(set(ids)) == 1 and store.counts()["queued"] == 1


def test_queue_full_counts_only_queued_and_replays_still_answer(store):
    a, _ = _new(store, idem_key="a", idem_hash="x", max_queued=2)
    _new(store, max_queued=2)
    with pytest.raises(QueueFull) as ei:
        _new(store, max_queued=2, retry_after=lambda q: 7)
    assert ei.value.retry_after == 7 and ei.value.queued == 2
    again, created = _new(store, idem_key="a", idem_hash="x", max_queued=2)
    assert again["id"] == a["id"] and not created
    store.transition(a["id"], ("queued",), "capturing")
    _new(store, max_queued=2)  # a slot freed


def test_refuse_blocks_new_jobs_but_not_replays(store):
    a, _ = _new(store, idem_key="a", idem_hash="x")
    with pytest.raises(Refused, match="faulted"):
        _new(store, refuse="station faulted: camera gone")
    assert _new(store, idem_key="a", idem_hash="x", refuse="station faulted")[0]["id"] == a["id"]


def test_transitions_are_guarded(store):
    job, _ = _new(store)
    assert store.transition(job["id"], ("queued",), "cancelled")["state"] == "cancelled"
    # a late "done" must not resurrect a cancelled job
    assert store.transition(job["id"], ("processing",), "done") is None
    assert store.get(job["id"])["state"] == "cancelled"
    with pytest.raises(ValueError):
        store.transition(job["id"], ("cancelled",), "exploded")


def test_list_filters_and_cursor(store):
    ids = [_new(store, part=f"p{i % 2}")[0]["id"] for i in range(5)]
    page1 = store.list(limit=2)
    assert [j["id"] for j in page1] == ids[::-1][:2]
    page2 = store.list(limit=2, before_seq=page1[-1]["seq"])
    assert [j["id"] for j in page2] == ids[::-1][2:4]
    assert {j["part_id"] for j in store.list(part_id="p1")} == {"p1"}
    assert len(store.list(state="queued")) == 5


def test_recover_fails_capturing_requeues_processing_with_frames(store):
    cap, _ = _new(store, part="cap")
    proc, _ = _new(store, part="proc")
    lost, _ = _new(store, part="lost")
    queued, _ = _new(store, part="queued")
    store.transition(cap["id"], ("queued",), "capturing")
    store.transition(proc["id"], ("queued",), "processing")
    store.transition(lost["id"], ("queued",), "processing")
    store.frames_dir(proc["id"]).mkdir(parents=True)
    (store.job_dir(proc["id"]) / "out.tmp").mkdir()
    orphan = store.jobs_dir / "deadbeef"
    orphan.mkdir()
    (store.job_dir(cap["id"])).mkdir()
    (store.job_dir(cap["id"]) / "frames.tmp").mkdir()

    rec = store.recover()
    assert rec["reprocess"] == [proc["id"]]
    assert set(rec["failed"]) == {cap["id"], lost["id"]}
    assert store.get(cap["id"])["error"] == "interrupted"
    assert store.get(lost["id"])["error"].startswith("interrupted")
    assert store.get(queued["id"])["state"] == "queued"
    assert not orphan.exists()
    assert not (store.job_dir(proc["id"]) / "out.tmp").exists()
    assert not (store.job_dir(cap["id"]) / "frames.tmp").exists()


def test_retention_deletes_oldest_finished_only(store):
    jobs = [_new(store, part=f"p{i}")[0] for i in range(4)]
    for j in jobs[:3]:
        store.transition(j["id"], ("queued",), "done")
        store.job_dir(j["id"]).mkdir()
    gone = store.enforce_retention(2)
    assert gone == [jobs[0]["id"]]
    assert not store.job_dir(jobs[0]["id"]).exists()
    assert store.get(jobs[3]["id"])["state"] == "queued"  # active jobs are never deleted
    assert store.delete(jobs[3]["id"]) is False


def test_writable_probe(store):
    assert store.writable()


def test_create_on_a_full_disk_raises_store_error_and_keeps_the_store(tmp_path):
    """A COMMIT refused for space (SQLite may roll back by itself) is a StoreError; the store recovers."""
    with small_disk(tmp_path / "disk", "1m") as disk:
        store = JobStore(disk)
        try:
            made = [_new(store, f"before-{i}")[0].id for i in range(3)]
            filler = disk / "filler"
            with filler.open("wb", buffering=0) as f, pytest.raises(OSError):
                while True:
                    f.write(b"\0" * 4096)
            with pytest.raises(StoreError, match="cannot write job store"):
                for i in range(2000):  # the WAL takes a few pages before the disk refuses one
                    made.append(_new(store, f"full-{i}" + "x" * 200)[0].id)
            assert not store._db.in_transaction
            assert [j.id for j in store.list(limit=5000)] == made[::-1]
            filler.unlink()
            assert store.writable()
            job, created = _new(store, "after")
            assert created and store.get(job.id).part_id == "after"
            assert store.integrity_check() == "ok"
        finally:
            store.close()
