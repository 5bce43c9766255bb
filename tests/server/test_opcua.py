"""The OPC UA Machine Vision server, driven by a real asyncua client against the running daemon on 127.0.0.1.

One daemon (uvicorn + the OPC UA server, ``ring24-opcua-simulated`` at 64 x 64
with a queue of 2 and a light board whose cable the tests can pull) serves
the module; each test opens its own client session.
"""

from __future__ import annotations

import asyncio
import contextlib
import shutil
import time

import pytest
from asyncua import Client, ua  # a runtime dependency (pyproject.toml): missing means a broken install, not a skip

from bench._daemon import free_port, small_profile
from drivers.lights.simulated import SimulatedDevice, SimulatedLightController
from server.station_factory import build_rig
from tests.server.conftest import LiveServer

MV = "http://opcfoundation.org/UA/MachineVision"
EVENTS = {1013: "JobStarted", 1019: "Error", 1020: "ErrorResolved", 1023: "Ready", 1024: "ResultReady",
          1025: "AcquisitionDone"}
QUEUE = 2


def opcua_profile(folder, port: int, **kw):
    path = small_profile(folder, base="ring24-opcua-simulated", size=64, queue_size=QUEUE, **kw)
    path.write_text(path.read_text().replace("opc.tcp://127.0.0.1:4840/", f"opc.tcp://127.0.0.1:{port}/"))
    return path


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("opcua")
    port = free_port()
    board = SimulatedDevice()
    factory = lambda profile: build_rig(profile, lights=SimulatedLightController(sim=board))  # noqa: E731
    with LiveServer(tmp / "data", profile=str(opcua_profile(tmp, port)), workers=1, rig_factory=factory) as srv:
        srv.board, srv.endpoint, srv.data = board, f"opc.tcp://127.0.0.1:{port}/relief", tmp / "data"
        srv.daemon.rig.poll_s = srv.daemon.rig.reopen_s = 0.1
        yield srv


class Plc:
    """One client session: the VisionSystem's nodes and every event it raised since connecting."""

    def __init__(self, client: Client):
        self.client, self.events = client, []

    def event_notification(self, event):  # asyncua subscription handler
        self.events.append((EVENTS.get(event.EventType.Identifier, "?"), event))

    async def setup(self):
        c = self.client
        if not hasattr(ua, "ResultDataType"):  # registered process-wide (the in-process server did it already)
            await c.load_data_type_definitions()
        self.ns = ns = await c.get_namespace_index(MV)
        self.vs = await c.nodes.objects.get_child(f"{ns}:VisionSystem")
        self.sm = await self.vs.get_child(f"{ns}:VisionStateMachine")
        self.auto = await self.sm.get_child(f"{ns}:AutomaticModeStateMachine")
        self.rm = await self.vs.get_child(f"{ns}:ResultManagement")
        sub = await c.create_subscription(20, self)
        await sub.subscribe_events(self.vs, [ua.NodeId(n, ns) for n in EVENTS])
        return self

    async def state(self) -> tuple[str, str]:
        main = await (await self.sm.get_child("0:CurrentState")).read_value()
        sub = await (await self.auto.get_child("0:CurrentState")).read_value()
        return main.Text, sub.Text

    async def wait_state(self, main: str, sub: str | None = None, timeout: float = 30):
        deadline = time.monotonic() + timeout
        while True:
            got = await self.state()
            if got[0] == main and (sub is None or got[1] == sub):
                return got
            assert time.monotonic() < deadline, f"state stays {got}, expected {main}/{sub}"
            await asyncio.sleep(0.05)

    async def wait_event(self, name: str, timeout: float = 60, **fields):
        deadline = time.monotonic() + timeout
        while True:
            for n, e in self.events:
                if n == name and all(getattr(getattr(e, k), "Id", getattr(e, k)) == v for k, v in fields.items()):
                    return e
            assert time.monotonic() < deadline, f"no {name} event {fields}; got {[n for n, _ in self.events]}"
            await asyncio.sleep(0.05)

    async def call(self, node, name, *args):
        return await node.call_method(f"{self.ns}:{name}", *args)

    async def automatic(self):
        deadline = time.monotonic() + 30
        while (await self.state())[0] != "Operational":
            if (await self.state())[0] == "Halted":
                await self.call(self.sm, "Reset")
            with contextlib.suppress(ua.UaStatusCodeError):  # devices still starting
                await self.call(self.sm, "SelectModeAutomatic")
            assert time.monotonic() < deadline, "SelectModeAutomatic never succeeded"
            await asyncio.sleep(0.05)
        return await self.wait_state("Operational", "Ready")

    async def start_job(self, meas: str, part: str, recipe: str = "fast", product: str = "carton",
                        parameters: ua.Variant | None = None):
        out = await self.call(self.auto, "StartSingleJob", ua.MeasIdDataType(Id=meas), ua.PartIdDataType(Id=part),
                              ua.RecipeIdExternalDataType(Id=recipe), ua.ProductIdDataType(Id=product),
                              parameters or ua.Variant([], ua.VariantType.ExtensionObject))
        return out[0].Id

    async def result(self, job_id: str, timeout_ms: int = 0):
        handle, result, error = await self.call(self.rm, "GetResultById", ua.ResultIdDataType(Id=job_id),
                                                ua.Variant(timeout_ms, ua.VariantType.Int32))
        assert error == 0
        return result


def run(station, test, **client_kw):
    """Run ``test(plc)`` in a fresh client session."""

    async def main():
        client = Client(station.endpoint, timeout=30, **client_kw)
        async with client:
            await test(await Plc(client).setup())

    asyncio.run(main())


def test_browse_and_the_state_machine(station):
    async def test(plc: Plc):
        type_def = await plc.vs.read_type_definition()
        assert type_def == ua.NodeId(1003, plc.ns)  # VisionSystemType from the imported nodeset
        assert (await plc.vs.read_browse_name()) == ua.QualifiedName("VisionSystem", plc.ns)
        assert await plc.automatic() == ("Operational", "Ready")
        await plc.call(plc.sm, "Halt")
        assert await plc.state() == ("Halted", "")
        with pytest.raises(ua.UaStatusCodeError) as refused:  # not from Halted: Reset first
            await plc.call(plc.sm, "SelectModeAutomatic")
        assert refused.value.code == ua.StatusCodes.BadInvalidState
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await plc.start_job("halted-1", "p-halted")
        assert refused.value.code == ua.StatusCodes.BadInvalidState
        await plc.call(plc.sm, "Reset")
        assert await plc.state() == ("Preoperational", "")
        await plc.call(plc.sm, "SelectModeAutomatic")
        assert await plc.wait_state("Operational", "Ready") == ("Operational", "Ready")
        await plc.wait_event("Ready")

    run(station, test)


def test_single_job_events_and_result_match_the_rest_record(station):
    async def test(plc: Plc):
        await plc.automatic()
        job_id = await plc.start_job("meas-0001", "part-0001")
        assert await plc.start_job("meas-0001", "part-0001") == job_id  # MeasId is the idempotency key
        ready = await plc.wait_event("ResultReady", ResultId=job_id)
        for name in ("JobStarted", "AcquisitionDone"):
            await plc.wait_event(name, JobId=job_id)
        assert ready.ResultState == 1 and ready.MeasId.Id == "meas-0001" and ready.PartId.Id == "part-0001"
        rest = station.client.get(f"/v1/inspections/{job_id}").json()
        res = await plc.result(job_id)
        assert rest["state"] == "done" and rest["part_id"] == res.PartId.Id == "part-0001"
        assert res.JobId.Id == res.ResultId.Id == job_id and res.ExternalRecipeId.Id == "fast"
        assert res.IsPartial is False and res.IsSimulated is True and res.ResultState == 1
        assert [v.Value for v in res.ResultContent[:2]] == [rest["verdict"], f"/v1/inspections/{job_id}"]
        assert {v.Value for v in res.ResultContent[2:]} == {a["href"] for a in rest["artifacts"]}
        assert rest["options"]["methods"] == ["l2"] and rest["options"]["foil"] is False  # the recipe
        t = res.ProcessingTimes
        assert t.AcquisitionDuration == pytest.approx(rest["timings"]["capture_s"] * 1000, abs=1)
        assert t.ProcessingDuration == pytest.approx(rest["timings"]["process_s"] * 1000, abs=1)
        assert station.client.get("/v1/inspections", params={"part_id": "part-0001"}).json()["count"] == 1
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await plc.start_job("meas-0002", "part-0002", recipe="no-such-recipe")
        assert refused.value.code == ua.StatusCodes.BadNotFound
        complete, count, _, results, error = await plc.call(
            plc.rm, "GetResultListFiltered", ua.Variant(0, ua.VariantType.Int32), ua.MeasIdDataType(Id="meas-0001"),
            ua.PartIdDataType(Id=""), ua.RecipeIdExternalDataType(Id=""), ua.RecipeIdInternalDataType(Id=""),
            ua.ConfigurationIdDataType(Id=""), ua.ConfigurationIdDataType(Id=""), ua.ProductIdDataType(Id=""),
            ua.JobIdDataType(Id=""), ua.Variant(0, ua.VariantType.UInt32), ua.Variant(0, ua.VariantType.UInt32),
            ua.Variant(0, ua.VariantType.Int32))
        assert (complete, count, error) == (True, 1, 0) and results[0].JobId.Id == job_id
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await plc.result("0" * 32)
        assert refused.value.code == ua.StatusCodes.BadNotFound

    run(station, test)


def test_parameters_override_the_recipe_or_are_refused(station):
    """``Parameters`` as KeyValuePairs or ``key=value`` Strings override the recipe's processing like the
    REST body's fields; an unknown key or solver parameter is ``BadInvalidArgument`` and queues nothing."""

    def kv(key, value):
        return ua.KeyValuePair(Key=ua.QualifiedName(key, 0), Value=ua.Variant(value))

    async def test(plc: Plc):
        await plc.automatic()
        pairs = ua.Variant([kv("methods", "l2,robust"), kv("robust.shadow_threshold", 0.08)],
                           ua.VariantType.ExtensionObject)
        strings = ua.Variant(["foil=true", 'outputs=["normal"]'], ua.VariantType.String)
        jobs = [await plc.start_job(f"meas-par-{i}", f"par-{i}", parameters=p) for i, p in enumerate((pairs, strings))]
        for job_id in jobs:
            await plc.wait_event("ResultReady", ResultId=job_id)
        first, second = (station.client.get(f"/v1/inspections/{j}").json()["options"] for j in jobs)
        assert first["methods"] == ["l2", "robust"] and first["params"]["robust"]["shadow_threshold"] == 0.08
        assert first["foil"] is False  # the recipe's, not overridden
        assert second["methods"] == ["l2"] and second["foil"] is True and second["outputs"] == ["normal"]
        for bad in (["colour=red"], ["robust.no_such_knob=1"], ["methods=l2", "methods=robust"], ["foil"]):
            with pytest.raises(ua.UaStatusCodeError) as refused:
                await plc.start_job("", "par-bad", parameters=ua.Variant(bad, ua.VariantType.String))
            assert refused.value.code == ua.StatusCodes.BadInvalidArgument, bad
        assert station.client.get("/v1/inspections", params={"part_id": "par-bad"}).json()["count"] == 0

    run(station, test)


def test_full_queue_is_refused_and_abort_cancels(station):
    import threading

    async def test(plc: Plc):
        await plc.automatic()
        gate = threading.Event()
        station.daemon.rig.submit(lambda rig: gate.wait(60))  # the rig is busy: every job stays queued
        try:
            ids = [await plc.start_job(f"full-{i}", f"full-{i}") for i in range(QUEUE)]
            assert await plc.state() == ("Operational", "SingleExecution")
            with pytest.raises(ua.UaStatusCodeError) as refused:
                await plc.start_job("full-x", "full-x")
            assert refused.value.code == ua.StatusCodes.BadResourceUnavailable
            await plc.call(plc.auto, "Abort")
        finally:
            gate.set()
        for job_id in ids:
            ready = await plc.wait_event("ResultReady", ResultId=job_id)
            assert ready.ResultState == 3  # Aborted
            assert station.client.get(f"/v1/inspections/{job_id}").json()["state"] == "cancelled"
        await plc.wait_state("Operational", "Ready")

    run(station, test)


def test_fault_is_the_error_state_until_resolved(station):
    async def test(plc: Plc):
        await plc.automatic()
        station.board.unplug()
        try:
            await plc.wait_state("Error")
            err = await plc.wait_event("Error")
            assert err.Message.Text.startswith("station fault: lights")
            with pytest.raises(ua.UaStatusCodeError) as refused:
                await plc.start_job("fault-1", "fault-1")
            assert refused.value.code == ua.StatusCodes.BadInvalidState
            await plc.call(plc.sm, "ConfirmAll")
        finally:
            station.board.replug()
        await plc.wait_event("ErrorResolved")
        await plc.wait_state("Operational", "Ready")  # back where it was before the fault

    run(station, test)


def test_a_dropped_client_does_not_matter(station):
    async def drop():
        client = Client(station.endpoint, timeout=30)
        await client.connect()
        client.uaclient.protocol.transport.abort()  # no CloseSession: the PLC lost its cable

    asyncio.run(drop())

    async def test(plc: Plc):
        await plc.automatic()
        job_id = await plc.start_job("after-drop", "after-drop")
        assert (await plc.wait_event("ResultReady", ResultId=job_id)).ResultState == 1

    run(station, test)


def test_secure_endpoint_trusts_only_listed_clients(station, tmp_path):
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from cryptography.x509.oid import ExtendedKeyUsageOID

    cert, key = tmp_path / "plc.der", tmp_path / "plc.pem"
    uri = "urn:example:plc"
    asyncio.run(setup_self_signed_certificate(key, cert, uri, "localhost", [ExtendedKeyUsageOID.CLIENT_AUTH],
                                              {"commonName": "test PLC"}))
    pki = station.data / "opcua" / "pki"
    assert (pki / "own" / "cert.der").is_file()

    async def connect():
        client = Client(station.endpoint, timeout=30)
        client.application_uri = uri
        await client.set_security_string(f"Basic256Sha256,SignAndEncrypt,{cert},{key},{pki / 'own' / 'cert.der'}")
        async with client:
            return await client.nodes.objects.get_child(f"{await client.get_namespace_index(MV)}:VisionSystem")

    with pytest.raises(Exception):
        asyncio.run(connect())
    rejected = list((pki / "rejected").iterdir())
    assert len(rejected) == 1 and rejected[0].read_bytes() == cert.read_bytes()
    shutil.move(rejected[0], pki / "trusted" / "plc.der")
    assert asyncio.run(connect()) is not None


def test_a_job_in_flight_survives_a_daemon_restart(tmp_path):
    """Queued over OPC UA, daemon stopped before the capture, restarted: the job runs and its
    ResultReady event and result carry the PLC's identifiers (kept in jobs/<id>/opcua.json)."""
    import threading

    port = free_port()
    prof = str(opcua_profile(tmp_path, port))
    endpoint = f"opc.tcp://127.0.0.1:{port}/relief"
    gate = threading.Event()
    with LiveServer(tmp_path / "data", profile=prof, workers=1) as srv:
        srv.endpoint = endpoint
        srv.daemon.rig.submit(lambda rig: gate.wait(60))  # hold the rig: the job stays queued
        ids = []

        async def first(plc: Plc):
            await plc.automatic()
            ids.append(await plc.start_job("restart-1", "restart-part", recipe="fast", product="lid"))

        try:
            run(srv, first)
            assert srv.client.get(f"/v1/inspections/{ids[0]}").json()["state"] == "queued"
        finally:
            stopper = threading.Thread(target=srv.daemon.jobs.stop)  # waits for the capture thread
            stopper.start()
            threading.Timer(0.3, gate.set).start()
            srv.daemon.rig.stop()  # the held command ends and the rig stops before it reaches the capture
            stopper.join(30)
    with LiveServer(tmp_path / "data", profile=prof, workers=1) as srv:
        srv.endpoint = endpoint

        async def second(plc: Plc):
            assert (await plc.state())[0] == "Preoperational"  # a new daemon: the PLC selects the mode again
            res = await plc.result(ids[0], timeout_ms=120_000)
            assert res.ResultState == 1 and res.MeasId.Id == "restart-1" and res.ProductId.Id == "lid"
            assert res.ExternalRecipeId.Id == "fast" and res.PartId.Id == "restart-part"

        run(srv, second)
        assert srv.client.get(f"/v1/inspections/{ids[0]}").json()["state"] == "done"


# A PLC in its own process builds its structures from the server's DataTypeDefinitions (nothing shared
# with the in-process server): what reaches the station is what the wire carried.
_FOREIGN_PLC = r"""
import asyncio, json, sys
from asyncua import Client, ua

async def main(endpoint):
    out = {}
    async with Client(endpoint, timeout=30, watchdog_intervall=10) as c:  # 1 s probes drop it on a busy host
        await c.load_data_type_definitions()
        ns = await c.get_namespace_index("http://opcfoundation.org/UA/MachineVision")
        vs = await c.nodes.objects.get_child(f"{ns}:VisionSystem")
        sm = await vs.get_child(f"{ns}:VisionStateMachine")
        auto = await sm.get_child(f"{ns}:AutomaticModeStateMachine")
        rm = await vs.get_child(f"{ns}:ResultManagement")
        await sm.call_method(f"{ns}:SelectModeAutomatic")
        for recipe in ("no-such-recipe", "fast"):
            try:
                job = await auto.call_method(f"{ns}:StartSingleJob", ua.MeasIdDataType(Id="wire-" + recipe),
                                             ua.PartIdDataType(Id="wire-part"), ua.RecipeIdExternalDataType(Id=recipe),
                                             ua.ProductIdDataType(Id="carton"),
                                             ua.Variant([], ua.VariantType.ExtensionObject))
            except ua.UaStatusCodeError as exc:
                out[recipe] = ua.status_codes.get_name_and_doc(exc.code)[0]
                continue
            _, res, _ = await rm.call_method(f"{ns}:GetResultById", ua.ResultIdDataType(Id=job[0].Id),
                                             ua.Variant(60_000, ua.VariantType.Int32))
            out[recipe] = {"job": job[0].Id, "state": res.ResultState, "recipe": res.ExternalRecipeId.Id,
                           "internal": res.InternalRecipeId.Id}
    print(json.dumps(out))

asyncio.run(main(sys.argv[1]))
"""


def test_a_plc_in_its_own_process_gets_its_recipe(station):
    """The RecipeId a separate client encodes reaches the station: ``fast`` runs L2 without foil, an
    unknown one is ``BadNotFound`` (the nodeset's empty id types once went out as null ExtensionObjects,
    and the station silently ran its default processing)."""
    import json
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _FOREIGN_PLC, station.endpoint], capture_output=True, text=True,
                          timeout=180)
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["no-such-recipe"] == "BadNotFound"
    fast = out["fast"]
    assert fast["state"] == 1 and fast["recipe"] == "fast" and fast["internal"] == "fast"
    rest = station.client.get(f"/v1/inspections/{fast['job']}").json()
    assert rest["options"]["methods"] == ["l2"] and rest["options"]["foil"] is False
    assert rest["options"]["recipe"] == rest["metrics"]["recipe"] == "fast"


def test_a_null_recipe_id_is_refused(station):
    """A null ExtensionObject as RecipeId (a client that did not load the data types) is refused, not
    run with the default processing."""

    async def test(plc: Plc):
        await plc.automatic()
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await plc.call(plc.auto, "StartSingleJob", ua.MeasIdDataType(Id="null-recipe"),
                           ua.PartIdDataType(Id="null-recipe"), ua.Variant(ua.ExtensionObject(),
                                                                           ua.VariantType.ExtensionObject),
                           ua.ProductIdDataType(Id="carton"), ua.Variant([], ua.VariantType.ExtensionObject))
        assert refused.value.code == ua.StatusCodes.BadInvalidArgument
        assert station.client.get("/v1/inspections", params={"part_id": "null-recipe"}).json()["count"] == 0

    run(station, test)
