"""The OPC UA Machine Vision server of the daemon: asyncua in its own thread and event loop.

:class:`OpcUaServer` loads the OPC 40100 nodeset shipped beside this module
(``Opc.Ua.MachineVision.NodeSet2.xml``, imported with ``Server.import_xml``,
never retyped), instantiates one ``VisionSystem`` object of
``VisionSystemType`` under ``Objects`` in the MachineVision namespace and
binds its methods (:mod:`server.opcua.methods`).

Threads: the broker's listener (:meth:`EventBroker.listen`) runs on the
station's threads and only hands each event to the server's loop
(``call_soon_threadsafe``); the loop's pump turns them into state changes
and OPC UA events (:mod:`server.opcua.state`). Method calls run on the loop
too, so the state machine is only ever touched by one thread. The daemon
starts the server before the rig (the client sees ``Preoperational`` while
the devices open) and stops it first.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from pathlib import Path

from server.events import DevicesEvent, InspectionEvent, StationEvent
from server.opcua.address_space import standard_address_space
from server.opcua.certs import TrustList, ensure_certificate
from server.opcua.methods import PlcMethods, guarded
from server.opcua.results import PlcJob, build_result
from server.opcua.state import Effect, VisionModel

__all__ = ["OpcUaServer", "MV_URI", "NODESET"]

log = logging.getLogger("relief.opcua")

MV_URI = "http://opcfoundation.org/UA/MachineVision"
NODESET = Path(__file__).with_name("Opc.Ua.MachineVision.NodeSet2.xml")

# numeric NodeIds in the MachineVision namespace, from the specification's NodeIds.csv
VISION_SYSTEM_TYPE = 1003
EVENT_TYPES = {"JobStartedEventType": 1013, "ErrorEventType": 1019, "ErrorResolvedEventType": 1020,
               "ReadyEventType": 1023, "ResultReadyEventType": 1024, "AcquisitionDoneEventType": 1025}
STATE_NODES = {"Preoperational": 5028, "Halted": 5029, "Error": 5030, "Operational": 5031,
               "Initialized": 5056, "Ready": 5057, "SingleExecution": 5058}
# subtypes of the abstract BinaryIdBaseDataType (3019) whose nodeset Definition lists no fields
ID_SUBTYPES = (3002, 3008, 3013)
METHODS = {"VisionStateMachine": ("SelectModeAutomatic", "Reset", "Halt", "ConfirmAll"),
           "VisionStateMachine/AutomaticModeStateMachine": ("StartSingleJob", "Stop", "Abort"),
           "ResultManagement": ("GetResultById", "GetResultListFiltered", "ReleaseResultHandle")}


class OpcUaServer:
    """One OPC UA server for one daemon.

    Parameters
    ----------
    daemon : server.app.Daemon
        Its ``jobs``, ``store``, ``rig``, ``broker``, ``profile``, ``settings``.
    config : server.profiles.models.OpcUaConfig
    data_dir : Path
        The daemon's data folder (certificates under ``opcua/pki``).
    """

    def __init__(self, daemon, config, data_dir: Path):
        self.daemon, self.config = daemon, config
        self.pki = Path(data_dir) / "opcua" / "pki"
        self.model = VisionModel()
        self.plc_jobs: dict[str, PlcJob] = {}
        self.methods = PlcMethods(self)
        s = daemon.settings
        self.rest_base = f"http://{s.host}:{s.port}" if s.port else ""
        self.simulated = daemon.profile.imager.kind == "simulated"
        self.ns: int | None = None
        self.ua = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queue: asyncio.Queue | None = None
        self._stopping: asyncio.Event | None = None
        self._pending: list = []
        self._lock = threading.Lock()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="relief-opcua", daemon=True)
        self._unlisten = daemon.broker.listen(self._on_event)

    # -- lifecycle (daemon thread) -----------------------------------------
    def start(self, timeout: float = 60.0) -> None:
        """Start the thread and wait until the endpoint listens.

        Raises
        ------
        RuntimeError
            The server could not start (bad endpoint, port in use, ...), with the reason.
        """
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError(f"the OPC UA server did not start within {timeout:g} s")
        if self._error is not None:
            raise RuntimeError(f"the OPC UA server could not start on {self.config.endpoint}: {self._error}")
        log.info("OPC UA server on %s", self.config.endpoint)

    def stop(self, timeout: float = 10.0) -> None:
        self._unlisten()
        loop = self._loop
        if loop is not None and self._stopping is not None:
            try:
                loop.call_soon_threadsafe(self._stopping.set)
            except RuntimeError:  # loop already closed
                pass
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _on_event(self, event) -> None:
        """Broker listener (station threads): hand the event to the loop, never block."""
        if not isinstance(event, (StationEvent, DevicesEvent, InspectionEvent)):
            return
        with self._lock:
            loop = self._loop
            if loop is None:
                self._pending.append(event)
                return
        try:
            loop.call_soon_threadsafe(self._queue.put_nowait, event)
        except RuntimeError:  # the loop closed: the server is stopping
            pass

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self._queue, self._stopping = asyncio.Queue(), asyncio.Event()
        try:
            server = await self._setup()
        except Exception as exc:  # reported by start()
            log.exception("OPC UA server setup failed")
            self._error = exc
            self._ready.set()
            return
        with self._lock:
            self._loop = asyncio.get_running_loop()
            for event in self._pending:
                self._queue.put_nowait(event)
            self._pending.clear()
        pump = asyncio.create_task(self._pump())
        self._ready.set()
        try:
            await self._stopping.wait()
        finally:
            pump.cancel()
            await server.stop()

    # -- address space -----------------------------------------------------
    async def _setup(self):
        import asyncua
        from asyncua import Server, ua

        cfg, profile = self.config, self.daemon.profile
        server = Server()
        async with standard_address_space(asyncua.__version__) as shelf:
            await server.init(shelf)
        server.set_endpoint(cfg.endpoint)
        server.set_server_name(f"Relief inspection station ({profile.name})")
        app_uri = f"urn:relief:station:{profile.name}"
        await server.set_application_uri(app_uri)
        policies = [ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt]
        if cfg.allow_anonymous:
            policies.append(ua.SecurityPolicyType.NoSecurity)
        server.set_security_policy(policies)
        cert, key = await ensure_certificate(self.pki, app_uri, cfg.endpoint.split("//")[1].split(":")[0])
        await server.load_certificate(str(cert))
        await server.load_private_key(str(key))
        if not cfg.trust_all_clients:
            server.set_certificate_validator(TrustList(self.pki))
        await server.import_xml(str(NODESET))
        self.ns = ns = await server.get_namespace_index(MV_URI)
        await _complete_id_types(server, ns)
        await server.load_data_type_definitions()
        self.ua = ua
        vs = await server.nodes.objects.add_object(ua.NodeId("VisionSystem", ns), ua.QualifiedName("VisionSystem", ns),
                                                   objecttype=ua.NodeId(VISION_SYSTEM_TYPE, ns))
        await self._bind(server, vs)
        await server.start()
        self.server = server
        await self._initial_state()
        return server

    async def _bind(self, server, vs) -> None:
        from asyncua import ua

        ns = self.ns
        for path, names in METHODS.items():
            parent = await vs.get_child([f"{ns}:{p}" for p in path.split("/")])
            for name in names:
                server.link_method(await parent.get_child(f"{ns}:{name}"), guarded(getattr(self.methods, name)))
        sm = await vs.get_child(f"{ns}:VisionStateMachine")
        auto = await sm.get_child(f"{ns}:AutomaticModeStateMachine")
        self._state_vars = []
        for machine in (sm, auto):
            cur = await machine.get_child("0:CurrentState")
            self._state_vars.append((cur, await cur.get_child("0:Id")))
        self._events = {name: await server.get_event_generator(ua.NodeId(num, ns), vs)
                        for name, num in EVENT_TYPES.items()}

    async def _initial_state(self) -> None:
        """Resume what the station already did: PLC jobs still active, devices up, a fault."""
        store = self.daemon.store
        for state in ("queued", "capturing", "processing"):
            for job in store.list(state=state, limit=10000):
                plc = PlcJob.load(store.job_dir(job.id))
                if plc is not None:
                    self.plc_jobs[job.id] = plc
        await self.apply([Effect("state", self.model.state, self.model.sub)])
        rig = self.daemon.rig
        if rig.devices:
            await self.apply(self.model.devices_up())
        if rig.state == "fault":
            await self.apply(self.model.station("fault", rig.fault_reason))

    # -- effects (loop) ------------------------------------------------------
    async def apply(self, effects: list[Effect]) -> None:
        """Write state changes into the address space and raise events, in order."""
        ua = self.ua
        for e in effects:
            if e.kind == "state":
                for (cur, cur_id), name in zip(self._state_vars, (e.name, e.sub)):
                    await cur.write_value(ua.LocalizedText(name or ""))
                    await cur_id.write_value(ua.NodeId(STATE_NODES[name], self.ns) if name else ua.NodeId())
            else:
                await self.raise_event(e.name, e.message, e.fields)

    async def raise_event(self, name: str, message: str, fields: dict, result=None) -> None:
        """Trigger one event; ``fields`` are plain strings for the id fields; ``result`` a ResultDataType."""
        ua = self.ua
        gen = self._events[name]
        ev = gen.event
        ev.Severity = 700 if name == "ErrorEventType" else 100
        ids = {"JobId": ua.JobIdDataType, "MeasId": ua.MeasIdDataType, "PartId": ua.PartIdDataType,
               "ExternalRecipeId": ua.RecipeIdExternalDataType, "ProductId": ua.ProductIdDataType}
        for key, cls in ids.items():
            if hasattr(ev, key) and fields.get(key):
                setattr(ev, key, cls(Id=fields[key]))
        if result is not None:
            for key in result.__dataclass_fields__:
                if hasattr(ev, key) and getattr(result, key) is not None:
                    setattr(ev, key, getattr(result, key))
            # the event's declared types (ResultStateDataType, BaseDataType[]) map to no variant type
            ev.data_types["ResultState"], ev.data_types["ResultContent"] = ua.VariantType.Int32, ua.VariantType.String
            ev.ResultContent = [v.Value for v in result.ResultContent]
        await gen.trigger(message=message)

    async def _pump(self) -> None:
        while True:
            event = await self._queue.get()
            try:
                await self._handle(event)
            except Exception:  # one bad event must not stop the server
                log.exception("OPC UA: handling %s failed", event)

    async def _handle(self, event) -> None:
        model = self.model
        if isinstance(event, DevicesEvent):
            await self.apply(model.devices_up())
        elif isinstance(event, StationEvent):
            await self.apply(model.station(event.state, event.reason))
        elif isinstance(event, InspectionEvent) and event.job.id in self.plc_jobs:
            job = event.job
            plc = self.plc_jobs[job.id]
            ids = {"MeasId": plc.meas_id, "PartId": job.part_id, "ExternalRecipeId": plc.recipe_id,
                   "ProductId": plc.product_id}
            if job.state == "processing" and job.capture_ended is not None and job.id in model.waiting:
                await self.apply(model.job_acquired(job.id, **ids))
            elif job.state in ("done", "failed", "cancelled"):
                await self.apply(model.job_gone(job.id))
                del self.plc_jobs[job.id]
                result = self.result(job, plc)
                await self.raise_event("ResultReadyEventType", f"result of job {job.id}: {job.verdict or job.state}",
                                       ids, result)

    def result(self, job, plc: PlcJob | None):
        """``ResultDataType`` of ``job``."""
        return build_result(self.ua, job, plc, profile=self.daemon.profile.name, rest_base=self.rest_base,
                            simulated=self.simulated)


async def _complete_id_types(server, ns: int) -> None:
    """Give the id types whose nodeset ``Definition`` is empty the fields of their base,
    ``BinaryIdBaseDataType`` (``Id``, ``Version``, ``Hash``), as OPC UA requires of a subtype's
    StructureDefinition; without it no client could put an ``Id`` into a ``RecipeId``.

    The definition names the type's own ``Default Binary`` encoding node: with a null
    ``DefaultEncodingId`` a client that loads the definitions (``load_data_type_definitions``)
    encodes a ``RecipeIdExternalDataType`` as a null ExtensionObject, and the recipe is lost on the
    wire. The XML import binds ``ua.<TypeName>`` to the base's class for these empty types; that
    alias is dropped here so that ``server.load_data_type_definitions()`` registers each type's own
    class with its own encoding (the server then decodes what such a client sends)."""
    from asyncua import ua

    base = await server.get_node(ua.NodeId(3019, ns)).read_data_type_definition()
    base_cls = ua.extension_objects_by_datatype.get(ua.NodeId(3019, ns))
    for num in ID_SUBTYPES:
        node = server.get_node(ua.NodeId(num, ns))
        own = await node.read_data_type_definition()
        if own is None or not own.Fields:
            d = ua.StructureDefinition(DefaultEncodingId=await _binary_encoding(node),
                                       BaseDataType=ua.NodeId(3019, ns), StructureType=base.StructureType,
                                       Fields=base.Fields)
            await node.write_attribute(ua.AttributeIds.DataTypeDefinition, ua.DataValue(ua.Variant(d)))
        name = (await node.read_browse_name()).Name
        if base_cls is not None and getattr(ua, name, None) is base_cls:
            delattr(ua, name)


async def _binary_encoding(node):
    """The ``Default Binary`` encoding node of a DataType node (``HasEncoding``), or a null NodeId."""
    from asyncua import ua

    for ref in await node.get_references(ua.ObjectIds.HasEncoding):
        if ref.BrowseName.Name == "Default Binary":
            return ref.NodeId
    return ua.NodeId()
