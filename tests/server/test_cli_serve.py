"""``relief serve`` refuses bad settings with one line and exit code 2, before binding anything."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from server.cli import app

runner = CliRunner()


@pytest.mark.parametrize("args,needle", [
    (["--port", "99999"], "port: Input should be less than or equal to 65535"),
    (["--workers", "0"], "workers: Input should be greater than or equal to 1"),
    (["--profile", "no-such-station"], "no profile named 'no-such-station'"),
    (["--log-level", "loud"], "choose one of"),
])
def test_bad_settings_exit_2_with_the_reason(tmp_path, args, needle):
    r = runner.invoke(app, ["serve", "--data", str(tmp_path / "data"), *args])
    assert r.exit_code == 2, r.output
    assert needle in " ".join(r.output.split()), r.output  # rich may wrap the usage-error box
    assert r.exception is None or isinstance(r.exception, SystemExit)
