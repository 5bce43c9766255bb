"""Small helpers shared by the CLI commands."""

from __future__ import annotations

from typing import NoReturn

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn


def fail(message: str, code: int = 2) -> NoReturn:
    """Print ``error: message`` to stderr and exit with ``code``."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def progress_bar() -> Progress:
    """A rich progress bar on stderr (hidden when stderr is not a terminal)."""
    return Progress(
        TextColumn("{task.description:<16}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(),
        transient=True,
    )
