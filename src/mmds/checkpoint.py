"""Loading training checkpoints (``checkpoint.pt``) without ever unpickling code.

A run folder may come from anyone (a shared drive, a colleague's archive), so every checkpoint is
read with ``torch.load(weights_only=True)``: tensors, numbers, strings, lists, tuples and dicts only.
Anything else (a pickled callable, a class instance) is refused with one line, before it runs.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import torch

from mmds.errors import MmdsRuntimeError
from mmds.fsio import write_bytes_atomic


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> dict:
    """The state dict saved at ``path`` (tensors mapped to ``device``)."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError:
        raise MmdsRuntimeError(f"{path}: not a checkpoint mmds wrote (it holds objects beyond tensors and plain "
                               "data; nothing of it was run): delete it, or start a new --out") from None
    except (RuntimeError, EOFError, ValueError) as exc:
        raise MmdsRuntimeError(f"{path}: unreadable checkpoint ({str(exc).splitlines()[0][:120]}): it is truncated "
                               "or damaged; delete it, or start a new --out") from None
    if not isinstance(state, dict):
        raise MmdsRuntimeError(f"{path}: not a checkpoint mmds wrote (expected a dict, got {type(state).__name__})")
    return state


def save_checkpoint(state: dict, path: str | Path) -> None:
    """Write ``state`` to ``path`` whole or not at all: serialised in memory first (so a full disk
    surfaces as the OS's ENOSPC, not as torch's zip-writer error), fsynced, then renamed."""
    buf = io.BytesIO()
    torch.save(state, buf)
    write_bytes_atomic(Path(path), buf.getbuffer())
