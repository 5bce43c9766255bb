"""API fuzzing of the live daemon from its own OpenAPI schema (schemathesis + hypothesis).

Every operation gets generated requests, valid and invalid, with the token;
each answer must be a non-5xx and conform to the schema (status code,
content type, body, headers, ``Allow`` on 405), and invalid data must be
refused. Not checked: that every schema-valid body is accepted, since some
rules are across fields or on the station's state (exactly one of ``light``
and ``channel``; chrome calibration needs distant lights) and are a 422. ``FUZZ_EXAMPLES`` sets examples per operation
(default 60; well over 1,000 cases in all, counted by the last test).
"""

from __future__ import annotations

import os

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from tests.server.conftest import TOKEN

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "60"))


@pytest.fixture(scope="module", autouse=True)
def _one_ast_parse_at_a_time():
    """Serialise ``ast.parse`` in this process while the fuzzing runs.

    CPython 3.11's AST constructor keeps its recursion depth per interpreter (cpython gh-106905), so
    Hypothesis parsing source (strategy and lambda descriptions) in the test thread while a thread of
    the in-process daemon parses too (numpy reads ``.npy`` headers with ``ast.literal_eval``, which calls
    ``ast.parse``) fails with "SystemError: AST constructor recursion depth mismatch", reported by
    Hypothesis as a flaky test. A lock around the one entry point removes the race, not the check.
    """
    import ast
    import threading

    lock, parse = threading.RLock(), ast.parse

    def locked(*args, **kwargs):
        with lock:
            return parse(*args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ast, "parse", locked)
        yield


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """The daemon of ``tests/server/conftest.py``'s ``live`` with 64 x 64 frames instead of 128 x 128.

    Every accepted ``POST /v1/inspections`` here is a real capture and solve with the fuzzed options
    (any method, depth, GIF), and they queue up behind each other while the other operations are
    fuzzed; nothing here looks at the images (the foil test of ``live`` is elsewhere), so quarter-size
    frames do the same HTTP work at a quarter of the solving.
    """
    from bench._daemon import small_profile
    from tests.server.conftest import LiveServer

    tmp = tmp_path_factory.mktemp("fuzz")
    with LiveServer(tmp / "data", profile=str(small_profile(tmp, size=64)), workers=1,
                    max_upload_bytes=3 * 2**20, max_upload_files=40) as srv:
        yield srv


CALLS: list[str] = []


def _schema():
    """The OpenAPI document the daemon serves at ``/openapi.json`` (built without starting it)."""
    import tempfile

    from server.app import create_app
    from server.config import load_settings

    with tempfile.TemporaryDirectory() as tmp:
        return create_app(load_settings(data_dir=tmp, tokens=[TOKEN])).openapi()


# the event stream never ends by design (tests/server/test_inspections.py reads it)
schema = schemathesis.openapi.from_dict(_schema()).exclude(path="/v1/events")


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
def test_every_operation_answers_without_5xx_and_as_documented(case, live):
    CALLS.append(f"{case.method} {case.path}")
    if case.path == "/v1/station/lights" and isinstance(case.body, dict):
        d = case.body.get("duration_s")
        if isinstance(d, (int, float)) and not isinstance(d, bool) and d > 0.05:
            case.body["duration_s"] = 0.05  # a light test holds the station for its duration (<= 30 s)
    case.call_and_validate(base_url=live.url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60,
                           excluded_checks=[positive_data_acceptance])


def test_enough_cases_were_generated():
    assert len(CALLS) >= min(1000, 17 * EXAMPLES), f"only {len(CALLS)} generated requests"
