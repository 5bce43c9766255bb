"""The job runner: queue -> capture -> pool -> verdict -> store -> events, with and without a rig."""

from __future__ import annotations

import threading

import pytest

from algorithms.render import carton
from algorithms.stack import save_stack
from server.events import EventBroker, InspectionDeleted, InspectionEvent
from server.job_runner import JobRunner
from server.rig_runner import RigRunner
from server.store import JobStore, Refused
from tests.server._runners import OPTIONS, Board, GatedPool, Recorder, metrics, profile, wait_for


class Station:
    """A rig runner and a job runner wired as the daemon wires them."""

    def __init__(self, tmp, *, pipelined=True, pool=None, retention=500, rig=True):
        tmp.mkdir(parents=True, exist_ok=True)
        self.prof = profile(tmp)
        self.store = JobStore(tmp / "data")
        self.broker = EventBroker()
        self.rec = Recorder(self.broker)
        self.pool = pool or GatedPool()
        self.board = Board()
        self.rig = RigRunner(self.prof, self.broker, metrics(), rig_factory=self.board, reopen_s=0.05,
                             poll_s=0.05, on_state=lambda: self.jobs.publish_state()) if rig else None
        self.jobs = JobRunner(self.prof, self.store, self.pool, self.broker, metrics(), rig=self.rig,
                              pipelined=pipelined, retention=retention)

    def __enter__(self):
        if self.rig is not None:
            self.rig.start()
        self.jobs.start()
        return self

    def __exit__(self, *exc):
        self.pool.gate.set()
        self.jobs.stop()
        if self.rig is not None:
            self.rig.stop()
        self.pool.close()
        self.store.close()

    def inspect(self, part: str):
        return self.jobs.submit_inspection(part_id=part, options=OPTIONS, profile=self.prof.name)[0]

    def wait(self, job_id: str, *states: str):
        wait_for(lambda: self.store.get(job_id).state in (states or ("done", "failed", "cancelled")),
                 what=f"{job_id} in {states}")
        return self.store.get(job_id)


def _staged(store: JobStore, job_id: str) -> None:
    """Frames of a rendered 32 x 32 carton under 12 distant lights, as an upload leaves them."""
    save_stack(carton(32, rig="distant12", seed=1).stack, store.frames_dir(job_id))


def test_an_inspection_goes_queued_capturing_processing_done_with_events(tmp_path):
    with Station(tmp_path) as st:
        job = st.inspect("p1")
        done = st.wait(job.id)
        assert done.state == "done" and done.verdict in ("pass", "fail") and done.attempts == 1
        assert done.artifact("report.json") is not None and done.artifact("frames/00.tif") is not None
        assert st.jobs.archived(job.id, 60) and (st.store.frames_dir(job.id) / "meta.json").is_file()  # after the verdict
        assert st.rec.states(job.id) == ["queued", "capturing", "processing", "done"]
        assert done.capture_started <= done.capture_ended <= done.finished_at
        stations = st.rec.station()
        assert "capturing" in stations and "processing" in stations and stations[-1] == "idle"
        assert all(a != b for a, b in zip(stations, stations[1:]))  # only changes are published


def test_capture_of_the_next_part_overlaps_processing(tmp_path):
    with Station(tmp_path) as st:
        st.pool.gate.clear()  # processing blocks until the test opens the gate
        a, b = st.inspect("a"), st.inspect("b")
        st.wait(b.id, "processing")  # b was captured while a is still in the pool
        wait_for(lambda: st.jobs.inflight == 2, what="both parts in the pool")
        assert st.store.get(a.id).state == "processing" and st.pool.submitted == [a.id, b.id]
        st.pool.gate.set()
        assert st.wait(a.id).state == st.wait(b.id).state == "done"


def test_without_pipelining_the_next_part_waits_for_the_result(tmp_path):
    with Station(tmp_path, pipelined=False) as st:
        st.pool.gate.clear()
        a, b = st.inspect("a"), st.inspect("b")
        st.wait(a.id, "processing")
        wait_for(lambda: st.jobs.inflight == 1)
        assert st.store.get(b.id).state == "queued"
        st.pool.gate.set()
        assert st.wait(b.id).state == "done"
        assert st.store.get(b.id).capture_started >= st.store.get(a.id).finished_at


def test_cancel_while_processing_is_final_and_the_late_result_is_dropped(tmp_path):
    with Station(tmp_path) as st:
        st.pool.gate.clear()
        job = st.inspect("c")
        st.wait(job.id, "processing")
        cancelled = st.jobs.cancel(job.id)
        assert cancelled.state == "cancelled" and cancelled.error == "cancelled"
        st.pool.gate.set()
        queued = st.inspect("next")
        st.wait(queued.id)
        assert st.store.get(job.id).state == "cancelled"
        assert st.jobs.cancel(job.id) is None  # already final
        assert st.rec.states(job.id)[-1] == "cancelled"


def test_a_dead_worker_is_retried_once_then_fails_with_the_reason(tmp_path):
    with Station(tmp_path, pool=GatedPool(broken=1)) as st:
        ok = st.wait(st.inspect("retried").id)
        assert ok.state == "done" and ok.attempts == 2 and st.pool.restarts == 1
    with Station(tmp_path / "again", pool=GatedPool(broken=2)) as st:
        bad = st.wait(st.inspect("lost").id)
        assert bad.state == "failed" and "worker process died" in bad.error and bad.attempts == 2


def test_a_faulted_rig_refuses_new_parts_and_keeps_queued_ones(tmp_path):
    with Station(tmp_path) as st:
        st.pool.gate.clear()
        st.wait(st.inspect("first").id, "processing")
        st.board.board.unplug()
        wait_for(lambda: st.jobs.state == "fault", what="fault")
        with pytest.raises(Refused, match="station faulted: lights"):
            st.inspect("refused")
        wait_for(lambda: st.rec.station()[-1] == "fault", what="the fault published")  # right after the state
        st.board.board.replug()
        wait_for(lambda: st.jobs.state != "fault", what="reopen")
        st.pool.gate.set()
        assert st.wait(st.inspect("after").id).state == "done"


def test_retention_deletes_the_oldest_finished_and_says_so(tmp_path):
    with Station(tmp_path, retention=1) as st:
        a = st.wait(st.inspect("old").id)
        b = st.wait(st.inspect("new").id)
        # retention runs right after b's result is stored, and says so when a is gone
        wait_for(lambda: any(isinstance(e, InspectionDeleted) and e.id == a.id for e in st.rec.events))
        # a's views may still have been written (they follow its verdict): once they are, nothing of a stays
        assert st.jobs.written(a.id, 60) and st.jobs.archived(a.id, 60)
        assert st.store.get(a.id) is None and not st.store.job_dir(a.id).exists()
        assert st.store.get(b.id).state == "done"


def test_analyses_run_without_a_rig(tmp_path):
    with Station(tmp_path, rig=False) as st:
        job_id = st.store.new_id()
        _staged(st.store, job_id)
        job = st.jobs.submit_analysis(job_id, part_id="upload", options=OPTIONS, profile=None)
        assert job.kind == "analysis" and job.state == "processing"
        done = st.wait(job_id)
        assert done.state == "done" and done.artifact("normal-l2.png") is not None
        assert st.rec.states(job_id) == ["processing", "done"]
        assert st.jobs.state == "idle"
        with pytest.raises(Refused, match="no rig"):
            st.inspect("needs-hardware")
        assert [e for e in st.rec.events if isinstance(e, InspectionEvent)][-1].job.verdict == done.verdict


def test_stopping_leaves_a_part_the_rig_never_started_queued(tmp_path):
    with Station(tmp_path) as st:
        release = threading.Event()
        hold = st.rig.submit(lambda rig: release.wait(30))  # the rig is busy with a light test, say
        wait_for(hold.running)
        job = st.inspect("waiting")
        wait_for(lambda: st.jobs._capturing is not None, what="its capture request queued behind the hold")
        threading.Timer(0.3, release.set).start()
        st.jobs.stop()
        assert st.store.get(job.id).state == "queued" and st.store.get(job.id).capture_started is None


class _EarlyQueue:
    """Stands in for a local pool's stage queue: hands the worker's early report to the runner, then
    holds the worker (before it writes the views) until ``views`` is set."""

    def __init__(self, jobs):
        self.jobs, self.views = jobs, threading.Event()

    def put(self, item):
        if len(item) == 3:
            self.jobs.views.report(item[0], item[2])
            assert self.views.wait(60)


def test_a_capture_is_done_at_its_verdict_and_its_views_follow(tmp_path, monkeypatch):
    import server.workers

    opts = {**OPTIONS, "depth": True}
    with Station(tmp_path) as st:
        queue = _EarlyQueue(st.jobs)
        monkeypatch.setattr(server.workers, "_STAGES", queue)
        job = st.jobs.submit_inspection(part_id="early", options=opts, profile=st.prof.name)[0]
        done = st.wait(job.id)
        # judged, every artifact listed; the views not written yet, the frames not archived yet
        assert done.verdict in ("pass", "fail") and done.metrics["checks"]
        views = [a for a in done.artifacts if not a.name.startswith("frames/")]
        assert {a.name for a in views} >= {"report.json", "normal-l2.png", "depth-l2.npy"}
        assert all(a.pending and a.bytes is None for a in views)
        assert not any(a.pending for a in done.artifacts if a.name.startswith("frames/"))
        assert not st.jobs.written(job.id, timeout=0) and st.store.raw_dir(job.id).is_dir()
        assert not st.store.out_dir(job.id).exists()
        queue.views.set()
        assert st.jobs.written(job.id, 60)
        full = st.store.get(job.id)
        assert full.state == "done" and full.verdict == done.verdict and full.error is None
        assert [a.name for a in full.artifacts] == [a.name for a in done.artifacts]  # the same list
        for a in full.artifacts:
            if not a.name.startswith("frames/"):
                assert (st.store.out_dir(job.id) / a.name).stat().st_size == a.bytes and a.etag
        assert st.jobs.archived(job.id, 60) and not st.store.raw_dir(job.id).exists()
        # done once when judged, once more (same state) with the sizes; the part finished once
        assert st.rec.states(job.id) == ["queued", "capturing", "processing", "done", "done"]
        assert [e.job.artifacts for e in st.rec.events if isinstance(e, InspectionEvent)
                and e.job.id == job.id][-1] == full.artifacts


def test_a_part_deleted_while_its_views_are_written_leaves_nothing_on_disk(tmp_path, monkeypatch):
    import server.workers

    with Station(tmp_path) as st:
        queue = _EarlyQueue(st.jobs)
        monkeypatch.setattr(server.workers, "_STAGES", queue)
        job = st.inspect("deleted-early")
        st.wait(job.id)
        assert not st.jobs.written(job.id, timeout=0)  # done at its verdict, the worker still holds its views
        assert st.jobs.delete(job.id) and st.store.get(job.id) is None
        # what a worker writing while the folder was removed leaves (rmtree and the writes raced: CI saw it)
        st.store.out_dir(job.id).mkdir(parents=True)
        (st.store.out_dir(job.id) / "normal-l2.png").write_bytes(b"written during the delete")
        queue.views.set()
        assert st.jobs.written(job.id, 60) and st.jobs.archived(job.id, 60)
        assert not st.store.job_dir(job.id).exists()
        assert st.wait(st.inspect("next").id).state == "done"


def test_views_that_fail_after_the_early_verdict_leave_the_listing_and_the_verdict_stands(tmp_path, monkeypatch):
    import server.workers

    class Failing(_EarlyQueue):
        def put(self, item):
            if len(item) == 3:
                self.jobs.views.report(item[0], item[2])
                raise OSError("No space left on device")

    with Station(tmp_path) as st:
        monkeypatch.setattr(server.workers, "_STAGES", Failing(st.jobs))
        job = st.inspect("full-disk")
        done = st.wait(job.id)
        assert st.jobs.written(job.id, 60)
        after = st.store.get(job.id)
        assert after.state == "done" and after.verdict == done.verdict in ("pass", "fail")
        assert after.error == "views not written: No space left on device"
        assert after.artifacts and all(a.name.startswith("frames/") and not a.pending for a in after.artifacts)
        assert st.jobs.archived(job.id, 60) and (st.store.frames_dir(job.id) / "meta.json").is_file()


def test_a_store_that_refuses_the_views_listing_releases_their_waiters(tmp_path, monkeypatch):
    """Views and the listing both refused for space: the verdict stands, the views stay pending (a start-up
    rewrites them), and a request waiting for them is answered at once, not at its timeout."""
    import server.workers
    from server.store import StoreError

    with Station(tmp_path) as st:
        queue = _EarlyQueue(st.jobs)
        monkeypatch.setattr(server.workers, "_STAGES", queue)
        real = st.store.transition

        def full(job_id, from_states, to_state, **fields):
            if tuple(from_states) == ("done",):
                raise StoreError("cannot write job store: database or disk is full")
            return real(job_id, from_states, to_state, **fields)

        monkeypatch.setattr(st.store, "transition", full)
        job = st.inspect("full-store")
        done = st.wait(job.id)
        waiter = threading.Thread(target=lambda: st.jobs.written(job.id, 120))
        waiter.start()
        queue.views.set()
        waiter.join(60)
        assert not waiter.is_alive(), "a request for the views still waits"
        after = st.store.get(job.id)
        assert after.state == "done" and after.verdict == done.verdict in ("pass", "fail")
        assert any(a.pending for a in after.artifacts) and st.store.raw_dir(job.id).is_dir()


def test_a_store_that_refuses_a_capture_state_fails_that_part_and_the_station_goes_on(tmp_path, monkeypatch):
    """The store refuses capturing -> processing (a full disk) three times: the capture thread survives, the
    part fails with the reason once the store takes it, and the next part is inspected."""
    from server.store import StoreError

    with Station(tmp_path) as st:
        real, refusals = st.store.transition, []

        def full(job_id, from_states, to_state, **fields):
            if tuple(from_states) == ("capturing",) and to_state == "processing" and len(refusals) < 3:
                refusals.append(job_id)
                raise StoreError("cannot write job store: database or disk is full")
            if refusals and len(refusals) < 3 and to_state == "failed":
                refusals.append(job_id)
                raise StoreError("cannot write job store: database or disk is full")
            return real(job_id, from_states, to_state, **fields)

        monkeypatch.setattr(st.store, "transition", full)
        first = st.inspect("refused")
        failed = st.wait(first.id)
        assert len(refusals) == 3
        assert failed.state == "failed" and failed.error.startswith("capture not recorded: cannot write job store")
        assert st.wait(st.inspect("after").id).state == "done"


def test_views_lost_after_the_early_verdict_are_written_again_at_start_up(tmp_path):
    """A daemon that stopped between a part's early verdict and its views: the next start writes them, keeps
    the verdict, then archives the frames."""
    with Station(tmp_path) as st:
        st.pool.gate.clear()
        job = st.inspect("lost-views")
        st.wait(job.id, "processing")
        assert st.store.raw_dir(job.id).is_dir()
        # what the early report left: done, judged, the views listed unwritten (then the daemon stopped)
        st.store.transition(job.id, ("processing",), "done", verdict="pass", metrics={"checks": []},
                            artifacts=[{"name": "report.json", "media_type": "application/json", "bytes": None,
                                        "etag": None}])
        st.pool.gate.set()
    again = Station(tmp_path, rig=False)  # the restart: recovery, then the runner starts
    try:
        recovered = again.store.recover()
        assert recovered["archive"] == [job.id]
        again.jobs.start(archive=recovered["archive"])
        assert again.jobs.written(job.id, 60)
        done = again.store.get(job.id)
        assert done.state == "done" and done.verdict == "pass" and done.error is None
        assert not any(a.pending for a in done.artifacts) and done.artifact("normal-l2.png").bytes > 0
        assert again.jobs.archived(job.id, 60) and not again.store.raw_dir(job.id).exists()
    finally:
        again.__exit__(None, None, None)
