"""The FastAPI application: ``create_app(settings)``.

The lifespan builds one :class:`Daemon` — job store, worker pool, event
broker, metrics, the rig runner (owner of the devices) and the job runner
(:mod:`server.rig_runner`, :mod:`server.job_runner`) — runs the store's crash recovery, and
tears everything down on shutdown. Handlers reach it through
``server.api.deps.DaemonDep``.
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Callable

from fastapi import FastAPI

from server import VERSION, errors, ui, ui_thumbs  # VERSION re-exported: the one version, from pyproject.toml
from server.calibration import CalibrationStore
from server.config import Settings
from server.events import EventBroker
from server.job_runner import JobRunner, prewarm_solver
from server.metrics import Metrics
from server.rig_runner import RigRunner
from server.shift import TREND_PARTS, Shift
from server.store import JobStore
from server.workers import WorkerPool

__all__ = ["create_app", "Daemon", "VERSION"]

log = logging.getLogger("relief.daemon")


class Daemon:
    """Everything one running daemon owns.

    Parameters
    ----------
    settings : Settings
    rig_factory : callable, optional
        ``profile -> Rig``; default ``server.station_factory.build_rig``.

    Attributes
    ----------
    store : JobStore
    broker : EventBroker
        ``broker.listen(fn)`` is the in-process hook on every event.
    rig : RigRunner
        The devices: state, health, light tests, calibration.
    jobs : JobRunner
        Submit, cancel and delete jobs; the station state.
    shift : Shift
        Pass / fail counters since the start of the shift (``server.shift``).
    jpegs : server.ui_thumbs.Maker
        Makes the status page's thumbnails of each part as its views are written.
    """

    def __init__(self, settings: Settings, rig_factory: Callable | None = None):
        from server.api.common import check_recipes
        from server.profiles import load_profile

        self.settings = settings
        self.profile = load_profile(settings.profile)
        check_recipes(self)  # a recipe no request could use stops the start, naming recipes.NAME
        st = self.profile.station
        self.queue_size = settings.queue_size or st.queue_size
        self.retention = settings.retention or st.retention
        rig_factory = rig_factory or _build_rig
        self.store = JobStore(settings.data_dir)
        self.broker = EventBroker()
        self.metrics = Metrics(self.store.counts)
        self.shift = Shift(settings.data_dir, self.broker, history=lambda: self.store.list(limit=TREND_PARTS + 50))
        self.pool = WorkerPool(settings.workers or st.workers, st.scheduler, on_stage=self._stage,
                               on_report=self._early, cache_dir=Path(settings.data_dir) / "cache")
        self.metrics.workers.set(self.pool.size)
        self.rig = RigRunner(self.profile, self.broker, self.metrics, rig_factory=rig_factory,
                             calibrations=CalibrationStore(settings.data_dir, self.profile.name),
                             on_state=self._state_changed)
        self.jobs = JobRunner(self.profile, self.store, self.pool, self.broker, self.metrics, rig=self.rig,
                              pipelined=settings.pipelined, retention=self.retention)
        self.jpegs = ui_thumbs.Maker(self.store, self.broker, ui.jpegs_ahead)  # the page's thumbnails, made ahead
        self.recovered: dict[str, list[str]] = {}
        self.opcua = None
        if self.profile.opcua is not None:  # OPC UA Machine Vision server (server/opcua, docs/opcua.md)
            from server.opcua import OpcUaServer

            self.opcua = OpcUaServer(self, self.profile.opcua, settings.data_dir)

    def start(self) -> None:
        self.recovered = self.store.recover()
        if any(self.recovered.values()):
            log.warning("recovery: failed %s, reprocessing %s", self.recovered["failed"], self.recovered["reprocess"])
        if self.opcua is not None:  # before the rig: a client sees Preoperational while the devices open
            self.opcua.start()
        self.rig.start()
        prewarm_solver(self.profile, self.rig, self.pool)  # the workers prepare the solve before the first part
        self.jobs.start(self.recovered["reprocess"], self.recovered["archive"])

    def _stage(self, job_id: str, stage: str) -> None:
        """A worker started pipeline ``stage`` of ``job_id`` (the pool's reader thread)."""
        jobs = getattr(self, "jobs", None)  # reports can only come once jobs run, but keep start-up safe
        if jobs is not None:
            jobs.stage(job_id, stage)

    def _early(self, job_id: str, summary: dict) -> None:
        """A worker has the report of station capture ``job_id``, its views still to be written (reader thread)."""
        jobs = getattr(self, "jobs", None)
        if jobs is not None:
            jobs.views.report(job_id, summary)

    def _state_changed(self) -> None:
        self.jobs.publish_state()

    def close(self) -> None:
        if self.opcua is not None:
            self.opcua.stop()
        self.broker.close()
        self.shift.close()
        self.jpegs.close()
        self.jobs.stop()
        self.rig.stop()
        self.pool.close()
        self.store.close()

    def versions(self) -> dict:
        import platform

        import numpy

        return {"relief": VERSION, "python": platform.python_version(), "numpy": numpy.__version__}


def _build_rig(profile):
    """``server.station_factory.build_rig``, imported when the rig runner opens the rig,
    so a broken hardware layer faults the station (503 with the reason) instead of
    stopping the daemon, which can still serve analyses and results."""
    from server.station_factory import build_rig

    return build_rig(profile)


def create_app(settings: Settings, *, rig_factory: Callable | None = None) -> FastAPI:
    """The daemon as an ASGI app (run it with uvicorn; see ``relief serve``).

    Parameters
    ----------
    settings : Settings
        From :func:`server.config.load_settings`.
    rig_factory : callable, optional
        Overrides how the rig is built from the profile.
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        daemon = Daemon(settings, rig_factory)
        app.state.daemon = daemon
        daemon.start()
        try:
            yield
        finally:
            daemon.close()

    app = FastAPI(
        title="Relief station",
        version=VERSION,
        description="Photometric-stereo inspection station: inspections, analyses, artifacts, station control.",
        lifespan=lifespan,
    )
    errors.install(app)
    from server.api.guard import RequestGuard
    from server.api.middleware import AccessLog, HeadAsGet, SecurityHeaders

    app.add_middleware(RequestGuard)
    app.add_middleware(HeadAsGet)
    app.add_middleware(SecurityHeaders)
    app.add_middleware(AccessLog)  # outermost: sees every request, including the guard's refusals
    from server.api.routes import analyses, events, health, inspections, shift, station, ui

    for mod in (inspections, analyses, station, events, shift):
        app.include_router(mod.router, prefix="/v1")
    app.include_router(health.router)
    app.include_router(ui.router)
    from server.api import openapi

    openapi.install(app)
    from pathlib import Path

    from server.api.files import JsonRangeStaticFiles

    app.mount("/static", JsonRangeStaticFiles(directory=Path(__file__).parent / "static"), name="static")
    return app
