"""The methods a PLC calls on ``VisionSystem``, bound with ``asyncua.Server.link_method``.

Each runs on the OPC UA server's event loop with ``(parent, *arguments)``
(arguments as ``ua.Variant``) and returns the output arguments as a list of
``ua.Variant``. Refusals are OPC UA status codes:

=====================================  ==========================================================
``BadInvalidState``                    the state machine does not allow the call now, or the
                                       station is faulted (the reason is logged)
``BadResourceUnavailable``             the station queue is full (or the job store cannot write)
``BadNotFound``                        unknown ``RecipeId``, unknown ``ResultId``
``BadInvalidArgument``                 empty or malformed ``PartId``; a ``MeasId`` reused with
                                       another part/recipe; an unknown ``ResultHandle``
=====================================  ==========================================================

``StartSingleJob`` goes through the same path as ``POST /v1/inspections``:
the request body is an :class:`server.models.InspectionCreate` built from the
recipe, checked by :func:`server.api.common.build_options`, submitted with
:meth:`server.job_runner.JobRunner.submit_inspection`; ``MeasId`` is the
idempotency key (same MeasId and body: the same job).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import time

from server.opcua.parameters import body_fields
from server.opcua.results import PlcJob, result_state
from server.opcua.state import InvalidState

__all__ = ["PlcMethods", "bad", "guarded"]

log = logging.getLogger("relief.opcua")


def bad(code: str, why: str):
    """A ``ua.UaStatusCodeError`` for the status code named ``code`` (the reason goes to the log)."""
    from asyncua import ua

    log.info("OPC UA call refused with %s: %s", code, why)
    return ua.UaStatusCodeError(getattr(ua.StatusCodes, code))


def guarded(fn):
    """``fn`` as asyncua wants a method callback: a refusal (``ua.UaStatusCodeError``) becomes the call's
    status code instead of ``BadUnexpectedError``; missing or extra arguments are ``BadArgumentsMissing``
    / ``BadTooManyArguments``."""
    import functools
    import inspect

    from asyncua import ua

    params = list(inspect.signature(fn).parameters.values())[1:]
    required = sum(p.default is inspect.Parameter.empty for p in params)

    @functools.wraps(fn)
    async def call(parent, *args):
        if len(args) < required:
            return ua.StatusCode(ua.StatusCodes.BadArgumentsMissing)
        if len(args) > len(params):
            return ua.StatusCode(ua.StatusCodes.BadTooManyArguments)
        try:
            return await fn(parent, *args)
        except ua.UaStatusCodeError as exc:
            return ua.StatusCode(exc.code)

    return call


def _id(arg, name: str = "argument", *, required: bool = False) -> str:
    """The ``Id`` of an id structure argument (``MeasIdDataType`` ...), or ``""``.

    An ExtensionObject the server could not decode (a type it does not know), and for a
    ``required`` argument a null ExtensionObject, raise ``BadInvalidArgument`` naming ``name``:
    a client that did not load the server's data types sends a null ExtensionObject for
    ``RecipeId``, and running the default processing instead of the recipe it named would be a
    silent wrong answer.
    """
    from asyncua import ua

    value = getattr(arg, "Value", arg)
    if isinstance(value, ua.ExtensionObject):
        if value.TypeId.is_null() and value.Body is None and not required:
            return ""
        raise bad("BadInvalidArgument",
                  f"{name} arrived as an ExtensionObject the server cannot read (TypeId {value.TypeId.to_string()}); "
                  f"the client must encode it as its OPC 40100 structure (load the server's data types first)")
    return "" if value is None else str(getattr(value, "Id", value) or "")


def _int(arg, default: int = 0) -> int:
    value = getattr(arg, "Value", arg)
    return default if value is None else int(value)


class PlcMethods:
    """Handlers of the VisionSystem's methods.

    Parameters
    ----------
    srv : server.opcua.server.OpcUaServer
        Gives the daemon, the state machine (``model``), ``apply`` and ``result``.
    """

    def __init__(self, srv):
        self.srv = srv
        self._handles: dict[int, tuple[str, ...]] = {}
        self._next = itertools.count(1)

    # -- recipes ---------------------------------------------------------
    @staticmethod
    def body(recipe_id: str, part_id: str, fields: dict | None = None):
        """The ``POST /v1/inspections`` body of a job: the part, the recipe (``[recipes.NAME]``) and the
        fields its ``Parameters`` set (:func:`server.opcua.parameters.body_fields`)."""
        from server.models import InspectionCreate

        return InspectionCreate(part_id=part_id, recipe=recipe_id or None, **(fields or {}))

    # -- VisionStateMachine ----------------------------------------------
    async def _transition(self, fn) -> list:
        try:
            effects = fn()
        except InvalidState as exc:
            raise bad("BadInvalidState", str(exc)) from None
        await self.srv.apply(effects)
        return []

    async def SelectModeAutomatic(self, parent):
        return await self._transition(self.srv.model.select_automatic)

    async def Reset(self, parent):
        return await self._transition(self.srv.model.reset)

    async def Halt(self, parent):
        out = await self._transition(self.srv.model.halt)
        self._cancel(lambda job: True)
        return out

    async def ConfirmAll(self, parent):
        n = self.srv.model.confirm_all()
        log.info("OPC UA ConfirmAll: %d error(s) acknowledged", n)
        return []

    # -- AutomaticModeStateMachine ---------------------------------------
    async def StartSingleJob(self, parent, meas, part, recipe, product, parameters=None):
        from asyncua import ua

        srv = self.srv
        try:
            srv.model.check_start()
        except InvalidState as exc:
            raise bad("BadInvalidState", str(exc)) from None
        meas_id, part_id = _id(meas, "MeasId"), _id(part, "PartId", required=True)
        recipe_id, product_id = _id(recipe, "RecipeId", required=True), _id(product, "ProductId")
        try:
            fields = body_fields(parameters)
        except ValueError as exc:
            raise bad("BadInvalidArgument", f"Parameters: {exc}") from None
        job, created = self._submit(meas_id, part_id, recipe_id, fields)
        plc = PlcJob(meas_id, recipe_id, product_id)
        if job.active:
            srv.plc_jobs[job.id] = plc
        if created:  # no await between the submission and this: the pump cannot see the job before
            plc.save(srv.daemon.store.job_dir(job.id))
            await srv.apply(srv.model.job_accepted(job.id, MeasId=meas_id, PartId=part_id,
                                                   ExternalRecipeId=recipe_id, ProductId=product_id))
        return [ua.Variant(ua.JobIdDataType(Id=job.id), ua.VariantType.ExtensionObject),
                ua.Variant(0, ua.VariantType.Int32)]

    def _submit(self, meas_id: str, part_id: str, recipe_id: str, fields: dict):
        """Queue the job exactly as ``POST /v1/inspections`` does; returns ``(job, created)``."""
        from pydantic import ValidationError

        from server.api.common import body_digest, build_options
        from server.errors import ApiError
        from server.store import IdempotencyConflict, QueueFull, Refused, StoreError

        daemon = self.srv.daemon
        try:
            body = self.body(recipe_id, part_id, fields)
            profile_name, options = build_options(daemon, body, station_only=True, frames=daemon.profile.geometry.k)
        except ApiError as exc:
            if exc.code == "unknown_recipe":
                raise bad("BadNotFound", exc.detail) from None
            raise bad("BadInvalidArgument", f"PartId {part_id!r} / recipe {recipe_id!r}: {exc}") from None
        except ValidationError as exc:
            raise bad("BadInvalidArgument", f"PartId {part_id!r} / recipe {recipe_id!r}: {exc}") from None
        digest = body_digest(body)
        try:
            return daemon.jobs.submit_inspection(
                part_id=part_id, options=options, profile=profile_name, idem_key=meas_id or None,
                idem_hash=digest if meas_id else None, max_queued=daemon.queue_size)
        except QueueFull as exc:
            raise bad("BadResourceUnavailable", f"the station queue is full ({exc})") from None
        except Refused as exc:
            raise bad("BadInvalidState", str(exc)) from None
        except IdempotencyConflict as exc:
            raise bad("BadInvalidArgument", f"MeasId {meas_id!r} was used for another part or recipe: {exc}") from None
        except StoreError as exc:
            raise bad("BadResourceUnavailable", f"job store: {exc}") from None

    def _cancel(self, which) -> int:
        """Cancel the PLC's active jobs for which ``which(job)`` holds; returns how many."""
        store, n = self.srv.daemon.store, 0
        for job_id in list(self.srv.plc_jobs):
            job = store.get(job_id)
            if job is not None and job.active and which(job) and self.srv.daemon.jobs.cancel(job_id) is not None:
                n += 1
        return n

    async def _stop(self, which) -> list:
        model = self.srv.model
        if model.state != "Operational" or model.sub != "SingleExecution":
            raise bad("BadInvalidState", f"no job is executing (the system is {model.state}/{model.sub})")
        self._cancel(which)
        return []

    async def Stop(self, parent):
        """Cancel the PLC's jobs whose acquisition has not started; the one being taken completes."""
        return await self._stop(lambda job: job.state == "queued")

    async def Abort(self, parent):
        """Cancel every active PLC job, also the one being captured or processed."""
        return await self._stop(lambda job: True)

    # -- ResultManagement ------------------------------------------------
    def _handle(self, job_ids) -> int:
        handle = next(self._next)
        self._handles[handle] = tuple(job_ids)
        while len(self._handles) > 1000:
            self._handles.pop(next(iter(self._handles)))
        return handle

    async def GetResultById(self, parent, result_id, timeout=None):
        from asyncua import ua

        job_id, store = _id(result_id), self.srv.daemon.store
        job = store.get(job_id)
        if job is None or job.kind != "inspection":
            raise bad("BadNotFound", f"no result {job_id!r}")
        deadline = time.monotonic() + max(0, _int(timeout)) / 1000.0
        while job.active and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
            job = store.get(job_id) or job
        result = self.srv.result(job, PlcJob.load(store.job_dir(job_id)))
        return [ua.Variant(self._handle([job_id]), ua.VariantType.UInt32),
                ua.Variant(result, ua.VariantType.ExtensionObject), ua.Variant(0, ua.VariantType.Int32)]

    async def GetResultListFiltered(self, parent, state, meas, part, ext_recipe, int_recipe, ext_conf, int_conf,
                                    product, job_id, max_results=None, start_index=None, timeout=None):
        """Results newest first, filtered by every non-empty argument (``ResultState`` 0: any)."""
        from asyncua import ua

        store = self.srv.daemon.store
        want = {"meas": _id(meas), "recipe": _id(ext_recipe), "internal": _id(int_recipe), "product": _id(product),
                "job": _id(job_id), "conf": _id(int_conf)}
        wanted_state = _int(state)
        jobs = [j for j in store.list(part_id=_id(part) or None, limit=10000) if j.kind == "inspection"]
        results = []
        for job in jobs:
            plc = PlcJob.load(store.job_dir(job.id)) or PlcJob(meas_id=job.idem_key or "")
            have = {"meas": plc.meas_id, "recipe": plc.recipe_id, "internal": plc.recipe_id or "default",
                    "product": plc.product_id, "job": job.id, "conf": self.srv.daemon.profile.name}
            if wanted_state and result_state(job) != wanted_state:
                continue
            if all(not v or have[k] == v for k, v in want.items()):
                results.append((job, plc))
        start, limit = _int(start_index), _int(max_results)
        page = results[start:start + limit] if limit > 0 else results[start:]
        values = [self.srv.result(j, p) for j, p in page]
        complete = start + len(page) >= len(results)
        return [ua.Variant(complete, ua.VariantType.Boolean), ua.Variant(len(results), ua.VariantType.UInt32),
                ua.Variant(self._handle(j.id for j, _ in page), ua.VariantType.UInt32),
                ua.Variant(values, ua.VariantType.ExtensionObject), ua.Variant(0, ua.VariantType.Int32)]

    async def ReleaseResultHandle(self, parent, handle):
        from asyncua import ua

        if self._handles.pop(_int(handle), None) is None:
            raise bad("BadInvalidArgument", f"no result handle {_int(handle)}")
        return [ua.Variant(0, ua.VariantType.Int32)]
