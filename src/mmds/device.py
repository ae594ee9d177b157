"""``--device`` names -> torch devices, with a clear error where CUDA is asked for and missing."""

from __future__ import annotations

import torch

from mmds.errors import MmdsError


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA when there is one, else CPU), ``cpu``, ``cuda`` or ``cuda:N``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise MmdsError(f"--device {name}: no CUDA device here (use cpu or auto)")
    return torch.device(name)
