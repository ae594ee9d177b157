"""The ``mmds`` command line (thin: options in, one library call, results out)."""

from mmds.cli import scale as _scale  # noqa: F401 - registers sweep on the app
from mmds.cli import train as _train  # noqa: F401 - registers pretrain, probe, eval and report on the app
from mmds.cli.app import app, main

__all__ = ["app", "main"]
