"""`python -m animaface.controller.model COMMAND`: the model commands on their own.

The same functions are registered in the main `animaface` command; this entry point lets them be
run (and tested) without it, with the same one-line error handling.
"""

from __future__ import annotations

import logging
import sys

import typer
from animaface.controller.errors import AnimafaceError
from animaface.controller.model.cli import register
from rich.console import Console

app = typer.Typer(name="animaface-model", no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)
bench_app = typer.Typer(no_args_is_help=True)
app.add_typer(bench_app, name="bench")
register(app, bench_app)


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug detail.")) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


def main() -> None:
    try:
        app()
    except AnimafaceError as err:
        Console(stderr=True, soft_wrap=True).print(f"[bold red]error:[/] {err}", highlight=False)
        sys.exit(2)


if __name__ == "__main__":
    main()
