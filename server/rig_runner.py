"""The rig runner: the only owner of the station's devices.

One thread opens the rig, runs queued commands on it one at a time and,
between commands, polls the devices' health. Everything that touches
hardware is such a command: a part's capture (:meth:`RigRunner.capture`,
asked for by the job runner), a light test (:meth:`RigRunner.call`), a
calibration capture (:meth:`RigRunner.calibrate`). Commands run in the
order they were asked for, so a calibration asked for during a capture
runs after it and before the next part's.

Rig states: ``idle``, ``capturing``, ``calibrating``, ``fault`` (the rig
could not be opened or a device reports unhealthy: queued commands fail
with :class:`StationBusy` and the thread retries opening every ``reopen_s``
seconds).

Every captured stack gets the calibration in force
(:meth:`server.calibration.Calibration.apply`) before it is handed back, so
the frames the job runner stores and the workers process are calibrated.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import asdict, dataclass, is_dataclass
from typing import Callable

from server.calibration import CalibrationStore, run_calibration
from server.events import CalibrationEvent, DevicesEvent, EventBroker
from server.metrics import Metrics

__all__ = ["RigRunner", "CaptureRequest", "StationBusy", "CalibrationRunning"]

log = logging.getLogger("relief.rig")


class StationBusy(Exception):
    """A hardware command could not run in time (the rig is busy or faulted)."""


class CalibrationRunning(Exception):
    """A calibration was asked for while another one is queued or running."""


@dataclass(frozen=True)
class CaptureRequest:
    """One part's capture, as the job runner asks for it.

    Attributes
    ----------
    cancel : threading.Event
        Set to abandon the capture (the rig stops between frames).
    on_start : callable
        Called on the rig thread just before the capture starts; returning
        ``False`` skips it (the job was cancelled while it waited).
    progress : callable, optional
        ``progress(done, total)`` on the rig thread after every step of the
        sequence (:meth:`drivers.rig.Rig.capture`): the hook for progress events.
    stack_buffer : callable, optional
        ``stack_buffer((k, h, w))``: the float32 array the rig writes the
        lit frames into (:meth:`drivers.rig.Rig.capture`), e.g. the mapped
        raw hand-off file (:func:`server.archive.raw_buffer`).
    landed : callable, optional
        ``landed(n)`` on the rig thread once frames ``0 .. n - 1`` of the
        stack buffer are final (:meth:`drivers.rig.Rig.capture`): a worker
        may start on them (:mod:`server.capture_stream`).
    """

    cancel: threading.Event
    on_start: Callable[[], bool] = lambda: True
    progress: Callable[[int, int], None] | None = None
    stack_buffer: Callable[[tuple[int, ...]], object] | None = None
    landed: Callable[[int], None] | None = None


def _device_dict(d) -> dict:
    if is_dataclass(d):
        return asdict(d)
    if hasattr(d, "model_dump"):
        return d.model_dump()
    return dict(d)


class RigRunner:
    """The rig thread and its command queue.

    Parameters
    ----------
    profile : server.profiles.StationProfile
    broker : EventBroker
        Gets ``devices`` and ``calibration`` events.
    metrics : Metrics
        Counts device errors.
    rig_factory : callable
        ``profile -> Rig`` (``server.station_factory.build_rig``).
    reopen_s : float
        Seconds between attempts to reopen a faulted rig.
    poll_s : float
        Seconds between device health polls while no command runs.
    calibrations : CalibrationStore, optional
        Where the profile's calibration is stored; none: captures are used as
        they come and :meth:`calibrate` is unavailable.
    on_state : callable, optional
        Called (no arguments, on any thread) whenever :attr:`state` may have
        changed; the job runner publishes the station state from it.
    """

    def __init__(self, profile, broker: EventBroker, metrics: Metrics, *, rig_factory: Callable,
                 reopen_s: float = 5.0, poll_s: float = 10.0, calibrations: CalibrationStore | None = None,
                 on_state: Callable[[], None] = lambda: None):
        self.profile, self.broker, self.metrics = profile, broker, metrics
        self.reopen_s, self.poll_s = reopen_s, poll_s
        self.calibrations = calibrations
        self.calibration = calibrations.active() if calibrations is not None else None
        self.on_state = on_state
        self._rig_factory = rig_factory
        self._rig = None
        self._fault: str | None = None
        self._activity: str | None = None  # "capturing" or "calibrating" while a command runs
        self._cal_lock = threading.Lock()
        self._cal_pending = False
        self._commands: list[tuple[Callable, Future]] = []
        self._cmd_lock = threading.Lock()
        self._devices: list[dict] = []
        self._wake, self._stop = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, name="relief-rig", daemon=True)

    # -- state -----------------------------------------------------------
    @property
    def state(self) -> str:
        """``fault``, ``calibrating``, ``capturing`` or ``idle``."""
        return "fault" if self._fault is not None else self._activity or "idle"

    @property
    def fault_reason(self) -> str | None:
        return self._fault

    @property
    def devices(self) -> list[dict]:
        return list(self._devices)

    @property
    def ready(self) -> bool:
        """Opened, not faulted, and every device healthy."""
        return self._fault is None and bool(self._devices) and all(d.get("healthy") for d in self._devices)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout)

    # -- commands --------------------------------------------------------
    def submit(self, fn: Callable) -> Future:
        """Queue ``fn(rig)`` for the rig thread; the future gets its result.

        The future fails with :class:`StationBusy` if the rig is faulted (or
        the runner stops) before the command runs.
        """
        fut: Future = Future()
        if self._fault is not None:
            fut.set_exception(StationBusy(f"station faulted: {self._fault}"))
            return fut
        with self._cmd_lock:
            self._commands.append((fn, fut))
        self._wake.set()
        return fut

    def call(self, fn: Callable, timeout: float = 30.0):
        """Run ``fn(rig)`` on the rig thread and return its result.

        Raises
        ------
        StationBusy
            The rig is faulted or did not get to it within ``timeout`` s.
        Exception
            Whatever ``fn`` raised.
        """
        fut = self.submit(fn)
        try:
            return fut.result(timeout)
        except FutureTimeout:
            fut.cancel()
            raise StationBusy(f"the station did not run the command within {timeout:g} s") from None

    def capture(self, request: CaptureRequest) -> Future:
        """Queue one capture; the future gets the calibrated stack, or ``None`` if skipped or cancelled.

        The future fails with :class:`StationBusy` when the command never
        ran (the job is untouched), or with the driver's error
        (:class:`drivers.rig.CaptureError` ...) when the capture failed; a
        failed capture is counted as a device error and re-checks the
        devices' health, which may fault the rig.
        """
        return self.submit(lambda rig: self._capture(rig, request))

    def _capture(self, rig, request: CaptureRequest):
        if not request.on_start():
            return None
        self._set_activity("capturing")
        try:
            stack = rig.capture(cancel=request.cancel, progress=request.progress, stack_buffer=request.stack_buffer,
                                landed=request.landed)
        except Exception as exc:  # a failed capture fails the part, and may fault the rig
            if request.cancel.is_set():  # stopped on request (drivers.rig.CaptureCancelled ...)
                return None
            self.metrics.device_errors.labels(getattr(exc, "kind", None) or "rig").inc()
            self._check_health(count=False)
            raise
        finally:
            self._set_activity(None)
        if request.cancel.is_set():
            return None
        return self.calibration.apply(stack) if self.calibration is not None else stack

    def calibrate(self, kind: str, *, timeout: float | None = None, **params) -> dict:
        """Capture a calibration target on the rig thread, store it and make it the calibration in force.

        Runs between captures: the part being captured finishes first, queued
        parts wait (state ``calibrating``) and then use the new calibration.

        Parameters
        ----------
        kind : {"chrome", "flat-field"}
        timeout : float, optional
            Seconds to wait (default: the sequence timeout + 120 s).
        **params
            ``threshold`` (chrome), ``grid`` (flat-field): see
            :func:`server.calibration.run_calibration`.

        Returns
        -------
        dict
            The stored record (``version``, ``kind``, ``created_at``, ``figures`` ...).

        Raises
        ------
        CalibrationRunning
            Another calibration is queued or running.
        StationBusy
            Faulted, or not run within ``timeout``.
        ValueError, algorithms.errors.CalibrationError, drivers.rig.CaptureError
            From :func:`server.calibration.run_calibration`.
        """
        if self.calibrations is None:
            raise StationBusy("this station keeps no calibration store")
        with self._cal_lock:
            if self._cal_pending:
                raise CalibrationRunning("a calibration is already queued or running; wait for it to finish")
            self._cal_pending = True
        try:
            return self.call(lambda rig: self._calibrate(rig, kind, params),
                             timeout if timeout is not None else self.profile.sequence.timeout_s + 120)
        finally:
            with self._cal_lock:
                self._cal_pending = False

    def _calibrate(self, rig, kind: str, params: dict) -> dict:
        from drivers.rig import CaptureError

        self._set_activity("calibrating")
        try:
            record, arrays = run_calibration(rig, self.profile, self.calibration, kind, **params)
            record = self.calibrations.save(record, arrays)
            self.calibration = self.calibrations.active()
            self.broker.publish(CalibrationEvent(kind, record["version"]))
            return record
        except CaptureError as exc:
            self.metrics.device_errors.labels(exc.kind or "rig").inc()
            self._check_health(count=False)
            raise
        finally:
            self._set_activity(None)

    # -- rig thread ------------------------------------------------------
    def _run(self) -> None:
        last_open = last_poll = 0.0
        while not self._stop.is_set():
            if self._fault is not None or self._rig is None:
                if self._rig is None and self._fault is None or time.monotonic() - last_open >= self.reopen_s:
                    last_open = time.monotonic()
                    self._open_rig()
                if self._fault is not None:
                    self._fail_commands()
                    self._wake.wait(0.2)
                    self._wake.clear()
                    continue
            if self._run_commands():
                continue
            if time.monotonic() - last_poll >= self.poll_s:
                last_poll = time.monotonic()
                self._check_health()
            self._wake.wait(0.5)
            self._wake.clear()
        self._fail_commands("the rig runner stopped")
        self._close_rig()

    def _run_commands(self) -> bool:
        """Run what is queued; ``True`` if anything ran."""
        with self._cmd_lock:
            cmds, self._commands = self._commands, []
        for fn, fut in cmds:
            if not fut.set_running_or_notify_cancel():
                continue
            if self._fault is not None:  # an earlier command faulted the rig
                fut.set_exception(StationBusy(f"station faulted: {self._fault}"))
                continue
            try:
                fut.set_result(fn(self._rig))
            except Exception as exc:  # handed to the caller
                fut.set_exception(exc)
        return bool(cmds)

    def _fail_commands(self, why: str | None = None) -> None:
        with self._cmd_lock:
            cmds, self._commands = self._commands, []
        for _, fut in cmds:
            if fut.set_running_or_notify_cancel():
                fut.set_exception(StationBusy(why or f"station faulted: {self._fault}"))

    def _open_rig(self) -> None:
        try:
            if self._rig is None:
                self._rig = self._rig_factory(self.profile)
            self._rig.open()
            self._refresh_devices()
            self._fault = self._unhealthy()
        except Exception as exc:  # any driver/factory failure is a fault with its reason
            self._fault = f"cannot open the rig: {exc}"
            self.metrics.device_errors.labels("rig").inc()
            self._close_rig()
        self.on_state()

    def _close_rig(self) -> None:
        if self._rig is not None:
            try:
                self._rig.close()
            except Exception as exc:  # closing a broken rig must not stop the daemon
                log.warning("closing the rig failed: %s", exc)
            self._rig = None

    def _refresh_devices(self) -> None:
        devices = [_device_dict(d) for d in self._rig.devices()] if self._rig is not None else []
        if devices != self._devices:
            self._devices = devices
            self.broker.publish(DevicesEvent(tuple(devices)))

    def _unhealthy(self) -> str | None:
        """The first unhealthy device as a fault reason, or ``None``."""
        bad = [d for d in self._devices if not d.get("healthy")]
        return f"{bad[0]['kind']} {bad[0]['name']}: {bad[0].get('error') or 'unhealthy'}" if bad else None

    def _check_health(self, *, count: bool = True) -> None:
        """Poll the devices; an unhealthy one faults the rig (counted as a device error
        unless the caller already counted the failure)."""
        try:
            self._refresh_devices()
        except Exception as exc:  # the rig cannot even report: treat as faulted
            self._fault = f"rig not responding: {exc}"
            bad = ["rig"]
        else:
            self._fault = self._unhealthy() or self._fault
            bad = [d["kind"] for d in self._devices if not d.get("healthy")]
        if self._fault is not None:
            if count:
                for kind in bad:
                    self.metrics.device_errors.labels(kind).inc()
            self._close_rig()
        self.on_state()

    def _set_activity(self, activity: str | None) -> None:
        self._activity = activity
        self.on_state()
