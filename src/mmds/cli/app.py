"""The ``mmds`` Typer app, its entry point and ``--version``. Commands register on :data:`app`
from their own modules (data.py, bags.py, share.py, train.py, scale.py, demo.py): each parses
options (most through its config, :func:`mmds.cli.options.command`), calls one library function and
prints the result.

User mistakes (:class:`mmds.MmdsError`) print one ``error:`` line and exit with status 2.
"""

from __future__ import annotations

from typing import Annotated

import typer

from mmds import __version__
from mmds.cli.common import main as _main
from mmds.cli.common import out

app = typer.Typer(
    name="mmds",
    no_args_is_help=True,
    add_completion=False,
    help="Multi-modal datasets and representation pretraining for visual RL.",
)


def _version(value: bool) -> None:
    if value:
        out.print(f"mmds {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """Multi-modal datasets and representation pretraining for visual RL."""


def main() -> None:
    """Console-script entry point (see :mod:`mmds.cli.common` for the exit statuses)."""
    _main(app)


if __name__ == "__main__":  # python -m mmds.cli.app: run the package's app (every command registered on it)
    from mmds.cli import main as _package_main

    _package_main()
