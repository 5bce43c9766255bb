"""``python -m server.cli`` = the ``relief`` console script."""

from server.cli import app

app(prog_name="relief")
