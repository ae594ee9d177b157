"""Sweeps: an experiment's datasets, pretraining and evaluation runs from one file (``mmds sweep``)."""

from mmds.sweep.execute import run_sweep
from mmds.sweep.spec import Sweep, load

__all__ = ["Sweep", "load", "run_sweep"]
