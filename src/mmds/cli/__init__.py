"""The ``mmds`` command line (thin: options in, one library call, results out)."""
# ruff: noqa: I001 - the modules are imported in the order `mmds --help` lists their commands

from mmds.cli import demo as _demo  # noqa: F401 - each module registers its commands on the app
from mmds.cli import data as _data  # noqa: F401
from mmds.cli import bags as _bags  # noqa: F401
from mmds.cli import share as _share  # noqa: F401
from mmds.cli import train as _train  # noqa: F401
from mmds.cli import scale as _scale  # noqa: F401
from mmds.cli.app import app, main

__all__ = ["app", "main"]
