"""A PLC on OPC UA against the same parts over REST: call -> result latency, one part at a time.

Starts ``relief serve`` (subprocess) with the ``ring24-opcua-simulated``
profile at 128 x 128 on free ports and drives N parts (20; ``--quick``: 5)

- ``opcua``: as a PLC would, with ``asyncua``: ``SelectModeAutomatic``
  once, then per part ``StartSingleJob(MeasId, PartId, RecipeId="fast",
  ProductId)``, wait for its ``ResultReadyEvent`` (subscription, 20 ms
  publishing interval), read it with ``GetResultById``; the time is from the
  call to the event (the read is timed separately);
- ``rest``: ``POST /v1/inspections`` with the same processing (``l2``, no
  foil) and poll ``GET /v1/inspections/{id}`` every 50 ms until it is final.

Both run in series on an idle station. ``station_median_s`` is the job's own
time in the station (created -> finished, from the REST record) and
``overhead_median_s`` the rest of the call -> result time: the transport and
the notification (OPC UA) or the post and the polling (REST). Timings on a shared machine are
noisy; compare medians.

``python -m bench opcua`` (``--quick``), or ``python bench/bench_opcua.py
--endpoint opc.tcp://HOST:PORT/relief`` to drive a running station as a PLC.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import tempfile
import time
from pathlib import Path

MV = "http://opcfoundation.org/UA/MachineVision"
RESULT_READY = 1024  # ResultReadyEventType in NodeIds.csv
TOKEN = "bench-token-0123456789"


class PlcSession:
    """The PLC side: one asyncua session on a station's VisionSystem.

    Usage::

        async with PlcSession("opc.tcp://127.0.0.1:4840/relief") as plc:
            await plc.automatic()
            job_id, seconds = await plc.inspect("meas-1", "part-1", "fast")
            result = await plc.result(job_id)   # ResultDataType
    """

    def __init__(self, endpoint: str, timeout: float = 30):
        from asyncua import Client

        # asyncua's watchdog probes the server every watchdog_intervall s and gives up after as long
        # (default 1 s): on a loaded station host that drops the session mid-run
        self.client = Client(endpoint, timeout=timeout, watchdog_intervall=10)
        self._ready: dict[str, asyncio.Future] = {}

    async def __aenter__(self):
        from asyncua import ua

        c = self.client
        await c.connect()
        await c.load_data_type_definitions()  # MeasIdDataType, ResultDataType ... from the server
        self.ns = ns = await c.get_namespace_index(MV)
        vs = await c.nodes.objects.get_child(f"{ns}:VisionSystem")
        self.sm = await vs.get_child(f"{ns}:VisionStateMachine")
        self.auto = await self.sm.get_child(f"{ns}:AutomaticModeStateMachine")
        self.rm = await vs.get_child(f"{ns}:ResultManagement")
        sub = await c.create_subscription(20, self)
        await sub.subscribe_events(vs, ua.NodeId(RESULT_READY, ns))
        return self

    async def __aexit__(self, *exc):
        await self.client.disconnect()

    def event_notification(self, event):  # asyncua subscription handler
        job_id = getattr(event.ResultId, "Id", None)  # may come before StartSingleJob's answer is read
        fut = self._ready.setdefault(job_id, asyncio.get_running_loop().create_future())
        if not fut.done():
            fut.set_result(event)

    async def automatic(self, timeout: float = 60) -> None:
        """``SelectModeAutomatic`` (retried while the devices start) until ``Operational``."""
        from asyncua import ua

        deadline = time.monotonic() + timeout
        while True:
            try:
                await self.sm.call_method(f"{self.ns}:SelectModeAutomatic")
                return
            except ua.UaStatusCodeError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.1)

    async def inspect(self, meas: str, part: str, recipe: str, product: str = "carton", timeout: float = 600):
        """``StartSingleJob`` and wait for its ``ResultReadyEvent``; returns ``(job_id, seconds)``."""
        from asyncua import ua

        loop = asyncio.get_running_loop()
        t0 = time.perf_counter()
        out = await self.auto.call_method(
            f"{self.ns}:StartSingleJob", ua.MeasIdDataType(Id=meas), ua.PartIdDataType(Id=part),
            ua.RecipeIdExternalDataType(Id=recipe), ua.ProductIdDataType(Id=product),
            ua.Variant([], ua.VariantType.ExtensionObject))
        job_id = out[0].Id
        fut = self._ready.setdefault(job_id, loop.create_future())
        await asyncio.wait_for(fut, timeout)
        return job_id, time.perf_counter() - t0

    async def result(self, job_id: str):
        from asyncua import ua

        _, result, _ = await self.rm.call_method(f"{self.ns}:GetResultById", ua.ResultIdDataType(Id=job_id),
                                                 ua.Variant(0, ua.VariantType.Int32))
        return result


async def drive_plc(endpoint: str, n: int, recipe: str = "fast") -> list[dict]:
    """``n`` parts through ``StartSingleJob``, one at a time; one row per part."""
    rows = []
    async with PlcSession(endpoint) as plc:
        await plc.automatic()
        stamp = int(time.time())
        for i in range(n):
            job_id, seconds = await plc.inspect(f"bench-{stamp}-{i}", f"opc-{i}", recipe)
            t0 = time.perf_counter()
            res = await plc.result(job_id)
            rows.append({"part": f"opc-{i}", "job": job_id, "call_to_event_s": seconds,
                         "read_s": time.perf_counter() - t0, "result_state": res.ResultState,
                         "verdict": res.ResultContent[0].Value})
    return rows


def drive_rest(port: int, n: int) -> list[dict]:
    """``n`` parts through ``POST /v1/inspections`` + polling, one at a time."""
    import httpx

    rows = []
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {TOKEN}"},
                      timeout=60) as c:
        for i in range(n):
            t0 = time.perf_counter()
            r = c.post("/v1/inspections", json={"part_id": f"rest-{i}", "methods": ["l2"], "foil": False})
            r.raise_for_status()
            while (job := c.get(r.headers["Location"]).json())["state"] not in ("done", "failed", "cancelled"):
                time.sleep(0.05)
            rows.append({"part": f"rest-{i}", "job": job["id"], "post_to_final_s": time.perf_counter() - t0,
                         "verdict": job["verdict"]})
    return rows


def _station_s(port: int, rows: list[dict]) -> None:
    """Add each job's ``station_s`` (created -> finished, the REST record's ``timings.total_s``)."""
    import httpx

    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as c:
        for r in rows:
            r["station_s"] = c.get(f"/v1/inspections/{r['job']}").json()["timings"]["total_s"]


def _summary(transport: str, rows: list[dict], key: str) -> dict:
    vals = [r[key] for r in rows]
    return {"bench": "call_to_result", "transport": transport, "parts": len(rows),
            "median_s": statistics.median(vals), "min_s": min(vals), "max_s": max(vals),
            "station_median_s": statistics.median(r["station_s"] for r in rows),
            "overhead_median_s": statistics.median(r[key] - r["station_s"] for r in rows),
            "pass": sum(r["verdict"] == "pass" for r in rows)}


def run(quick: bool) -> list[dict]:
    from bench._daemon import free_port, small_profile, start, stop

    n = 5 if quick else 20
    with tempfile.TemporaryDirectory(prefix="relief-bench-opcua-") as d:
        tmp = Path(d)
        port, opc_port = free_port(), free_port()
        prof = small_profile(tmp, "bench-opcua", base="ring24-opcua-simulated", size=128, workers=1)
        prof.write_text(prof.read_text().replace("127.0.0.1:4840/", f"127.0.0.1:{opc_port}/"))
        proc = start(prof, tmp / "data", port, TOKEN, timeout=300)  # asyncua's Server.init is slow under load
        try:
            drive_rest(port, 1)  # warm-up: worker start, first capture
            plc = asyncio.run(drive_plc(f"opc.tcp://127.0.0.1:{opc_port}/relief", n))
            rest = drive_rest(port, n)
            _station_s(port, plc + rest)
        finally:
            stop(proc)
    rows = [_summary("opcua", plc, "call_to_event_s"), _summary("rest", rest, "post_to_final_s")]
    rows[0]["read_median_s"] = statistics.median(r["read_s"] for r in plc)
    rows.append({"bench": "opcua_minus_rest", "transport": "-", "parts": n,
                 "median_s": rows[0]["median_s"] - rows[1]["median_s"]})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description="Drive parts through a running station's OPC UA server as a PLC.")
    ap.add_argument("--endpoint", required=True, help="opc.tcp://HOST:PORT/relief")
    ap.add_argument("--parts", type=int, default=20)
    ap.add_argument("--recipe", default="fast", help="a RecipeId of the station's profile ([opcua.recipes.*])")
    args = ap.parse_args()
    rows = asyncio.run(drive_plc(args.endpoint, args.parts, args.recipe))
    for r in rows:
        print(f"{r['part']:>8}  job {r['job']}  {r['call_to_event_s'] * 1000:8.1f} ms  "
              f"ResultState {r['result_state']}  {r['verdict']}")
    print(f"median call -> ResultReadyEvent: {statistics.median(r['call_to_event_s'] for r in rows) * 1000:.1f} ms")


if __name__ == "__main__":
    main()
