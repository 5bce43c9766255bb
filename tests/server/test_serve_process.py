"""``relief serve`` as a process: the banner says where the token is (never the token), HEAD works
for probes, and every request is one JSON line on stderr with its request id."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import httpx
import pytest

from bench._daemon import small_profile

TOKEN = "serve-process-token-42"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("serve")
    port = _free_port()
    env = dict(os.environ, RELIEF_API_TOKEN=TOKEN)
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--data", str(tmp / "data"), "--port", str(port), "--workers", "1",
                             "--profile", str(small_profile(tmp, size=64))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        assert proc.poll() is None and time.monotonic() < deadline, "relief serve did not come up"
        time.sleep(0.2)
    yield proc, url
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()


def _logs(proc) -> tuple[str, list[dict]]:
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    lines = [json.loads(ln) for ln in err.splitlines() if ln.startswith("{")]
    return out + err, lines


def test_head_answers_like_get_without_a_body(served):
    _, url = served
    for path in ("/", "/healthz", "/v1/station"):
        get, head = httpx.get(url + path), httpx.head(url + path)
        assert head.status_code == get.status_code == 200, path
        assert head.content == b"" and head.headers["content-type"] == get.headers["content-type"], path
    assert httpx.head(url + "/v1/inspections/nope").status_code == 404


def test_access_log_and_banner(served):
    proc, url = served
    r = httpx.get(url + "/no/such/page", headers={"X-Request-ID": "plc-line3-000042"})
    assert r.status_code == 404 and r.headers["x-request-id"] == "plc-line3-000042"
    denied = httpx.post(url + "/v1/inspections", json={"part_id": "x"}, headers={"Authorization": "Bearer wrong-token-1"})
    assert denied.status_code == 403 and len(denied.headers["x-request-id"]) == 16
    nan = httpx.post(url + "/v1/station/lights", content=b'{"light": 0, "duration_s": NaN}',
                     headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
    assert nan.status_code == 422 and "finite number" in nan.json()["detail"], nan.text
    text, lines = _logs(proc)
    assert TOKEN not in text, "the API token must never be printed or logged"
    assert "Traceback" not in text, text[-3000:]  # a clean stop, even with the worker pool still starting
    assert "API token:   in $RELIEF_API_TOKEN" in text
    access = [ln for ln in lines if ln["logger"] == "relief.access"]
    miss = [ln for ln in access if ln["request_id"] == "plc-line3-000042"]
    assert miss and miss[0]["status"] == 404 and miss[0]["level"] == "warning" and miss[0]["path"] == "/no/such/page"
    assert any(ln["status"] == 403 and ln["request_id"] == denied.headers["x-request-id"] for ln in access)
    assert any(ln["status"] == 200 and ln["path"] == "/healthz" and ln["level"] == "info" for ln in access)
