"""Finding, reading and validating profile files; the shipped ones live in ``server/profiles/*.toml``."""

from __future__ import annotations

import tomllib
from pathlib import Path

from pydantic import ValidationError

from server.profiles.models import ProfileError, StationProfile

__all__ = ["DEFAULT_PROFILE", "profile_dir", "list_profiles", "parse_profile", "load_profile"]

DEFAULT_PROFILE = "ring24-simulated"
_DIR = Path(__file__).resolve().parent


def profile_dir() -> Path:
    """The folder of the shipped profiles."""
    return _DIR


def list_profiles() -> list[str]:
    """Names of the shipped profiles, sorted."""
    return sorted(p.stem for p in _DIR.glob("*.toml"))


def _format_errors(exc: ValidationError) -> str:
    lines = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e["loc"] if not str(p).startswith("function-after"))
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown key (check the spelling; see docs/rig.md)"
        lines.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(lines)


def parse_profile(text: str, source: str | Path | None = None) -> StationProfile:
    """Validate TOML text as a :class:`StationProfile`.

    Raises
    ------
    ProfileError
        Invalid TOML (with line/column) or an invalid key (named).
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"not valid TOML: {exc}", source) from None
    try:
        prof = StationProfile.model_validate(data)
    except ValidationError as exc:
        raise ProfileError(_format_errors(exc), source) from None
    prof._source = None if source is None else Path(source)
    prof._text = text
    return prof


def load_profile(name_or_path: str | Path = DEFAULT_PROFILE) -> StationProfile:
    """Load a shipped profile by name, or a profile file by path.

    Parameters
    ----------
    name_or_path : str or Path
        A name from :func:`list_profiles` (``"ring24-simulated"``), or the
        path of a ``.toml`` file.

    Raises
    ------
    ProfileError
        No such profile (the message lists the shipped names), unreadable
        file, invalid TOML, or an invalid key.
    """
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file() or len(p.parts) > 1:
        path = p
    else:
        path = _DIR / f"{name_or_path}.toml"
        if not path.is_file():
            raise ProfileError(f"no profile named {str(name_or_path)!r}; shipped: {', '.join(list_profiles())}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ProfileError(f"cannot read profile: {exc}", path) from None
    return parse_profile(text, path)
