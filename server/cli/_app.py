"""The ``relief`` Typer application; command modules register on it."""

import typer

app = typer.Typer(
    name="relief",
    help="Relief: photometric-stereo inspection of specular cartons (embossing, creases, foil).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
