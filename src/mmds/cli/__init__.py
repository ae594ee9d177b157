"""The ``mmds`` command line (thin: options in, one library call, results out)."""

from mmds.cli.app import app, main

__all__ = ["app", "main"]
