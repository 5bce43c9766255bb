"""Fixtures shared by every test folder."""

from tests.system import simavr_tools  # noqa: F401  (fixture: skip, or fail in CI, without simavr)
