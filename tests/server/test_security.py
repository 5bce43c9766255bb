"""Security of the HTTP surface: CSP on pages, no CORS, constant-time tokens, paths stay inside the data folder."""

from __future__ import annotations

import inspect
import re

from server.api import deps
from server.api.middleware import CSP


def test_status_page_has_a_csp_without_inline_script(live):
    from server.ui_style import SCRIPT, SCRIPT_CSP_SOURCE

    # the one inline script is the page's own relief.js, allowed by its hash; nothing else inline could run
    assert next(d for d in CSP.split("; ") if d.startswith("script-src ")) == f"script-src 'self' {SCRIPT_CSP_SOURCE}"
    for path in ("/", "/ui/station", "/ui/inspections"):
        r = live.client.get(path)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html"), path
        assert r.headers["content-security-policy"] == CSP and "'unsafe-inline'" not in CSP
        assert r.headers["x-frame-options"] == "DENY" and r.headers["x-content-type-options"] == "nosniff"
        scripts = re.findall(r"<script\b[^>]*>(.*?)</script>", r.text, flags=re.S)
        assert [s for s in scripts if s.strip()] == ([SCRIPT] if path == "/" else []), f"inline script on {path}"
        assert not re.search(r"\son[a-z]+\s*=", r.text) and " style=" not in r.text, f"inline handler/style on {path}"


def test_no_cors_for_other_origins(live):
    r = live.client.get("/v1/station", headers={"Origin": "http://evil.example"})
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
    pre = live.anon.options("/v1/inspections", headers={"Origin": "http://evil.example",
                                                         "Access-Control-Request-Method": "POST"})
    assert pre.status_code == 405 and "access-control-allow-origin" not in pre.headers


def test_tokens_are_compared_in_constant_time():
    assert "hmac.compare_digest" in inspect.getsource(deps.token_ok)


def test_artifact_paths_cannot_leave_the_data_folder(live):
    job = live.client.post("/v1/inspections", json={"part_id": "sec-1"}).json()["id"]
    assert live.wait(job)["state"] == "done"
    for name in ("../../jobs.sqlite", "..%2F..%2Fjobs.sqlite", "%2e%2e/%2e%2e/api-token", "/etc/passwd",
                 "frames/../../../api-token", "..\\\\..\\\\api-token"):
        r = live.client.get(f"/v1/inspections/{job}/artifacts/{name}")
        assert r.status_code in (400, 404), (name, r.status_code)
        assert b"test-token" not in r.content and b"SQLite" not in r.content
