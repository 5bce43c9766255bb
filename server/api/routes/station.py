"""``/v1/station``: state, devices, queue; manual light test."""

from __future__ import annotations

from fastapi import APIRouter

from server.api.deps import DaemonDep, ReadAuth, WriteAuth
from server.errors import ApiError
from server.models import ErrorBody, LightTest, LightTestResult, StationPublic
from server.station import StationBusy

router = APIRouter(prefix="/station", tags=["station"])


def station_public(daemon) -> StationPublic:
    st = daemon.station
    return StationPublic(
        state=st.state, reason=st.fault_reason, profile=daemon.profile.name, devices=st.devices,
        queue_depth=daemon.store.counts()["queued"], queue_size=daemon.queue_size, processing=st.inflight,
        workers=daemon.pool.size, worker_pool=daemon.pool.kind, pipelined=st.pipelined, versions=daemon.versions(),
    )


@router.get("", response_model=StationPublic, dependencies=[ReadAuth])
def get_station(daemon: DaemonDep):
    """What the station is doing, its devices (identity, health) and its capacity."""
    return station_public(daemon)


@router.post("/lights", response_model=LightTestResult, dependencies=[WriteAuth],
             responses={422: {"model": ErrorBody}, 503: {"model": ErrorBody}})
def light_test(body: LightTest, daemon: DaemonDep):
    """Light one channel at ``level`` for ``duration_s`` (runs between captures, on the station thread)."""
    try:
        result = daemon.station.call(lambda rig: rig.light_test(body.channel, body.level, body.duration_s),
                                     timeout=body.duration_s + 60)
    except StationBusy as exc:
        raise ApiError(503, "station_busy", str(exc)) from None
    except ValueError as exc:
        raise ApiError(422, "invalid_request", str(exc)) from None
    except Exception as exc:  # driver errors: the device's own words
        raise ApiError(503, "device_error", f"light test failed: {exc}") from None
    return LightTestResult(channel=body.channel, level=body.level, duration_s=body.duration_s,
                           result=result if isinstance(result, dict) else None)
