"""Feature spread: does an encoder still tell frames apart?

``spread`` = the mean over feature dimensions of each dimension's standard deviation across
frames. A collapsed encoder (nearly the same features whatever the input) has a spread near 0
however good its training loss looks; a standardised linear probe rescales such a code and hides
it, a frozen-feature RL agent does not. The trainer reports the exported encoder's spread on
held-out frames (the last ``holdout`` fraction of episodes, never trained on) *relative* to the
same architecture freshly initialised (the same seed: the weights training started from), and
warns when it falls below :data:`COLLAPSE_THRESHOLD`.
"""

from __future__ import annotations

import numpy as np
import torch

#: relative spread below which features are reported as collapsed (healthy runs measure 1-20;
#: the collapsed encoders that motivated the check measured 0.001-0.08)
COLLAPSE_THRESHOLD = 0.1
MAX_FRAMES = 256


def holdout_episodes(n_episodes: int, fraction: float) -> list[int]:
    """The last ``fraction`` of episodes (at least one when there are 3 or more; none below 3 or
    with ``fraction`` 0, when the spread is measured on training frames)."""
    if fraction <= 0 or n_episodes < 3:
        return []
    return list(range(n_episodes - max(1, int(round(n_episodes * fraction))), n_episodes))


def evenly(frames: np.ndarray, n: int = MAX_FRAMES) -> np.ndarray:
    """At most ``n`` frames spread evenly over ``frames`` (sorted)."""
    if len(frames) <= n:
        return frames
    return frames[np.linspace(0, len(frames) - 1, n).round().astype(np.int64)]


@torch.no_grad()
def features(encoder: torch.nn.Module, obs: dict[str, torch.Tensor], batch_size: int = 64) -> torch.Tensor:
    """``(N, F)`` float32 features of ``obs`` ``{feature: (N, C, H, W)}`` in eval mode (restores the mode)."""
    was = encoder.training
    encoder.eval()
    try:
        n = len(next(iter(obs.values())))
        dev = next(encoder.parameters()).device
        return torch.cat([encoder({k: v[i:i + batch_size].to(dev) for k, v in obs.items()}).float().cpu()
                          for i in range(0, n, batch_size)])
    finally:
        encoder.train(was)


def spread(feats: torch.Tensor) -> float:
    """Mean over dimensions of the per-dimension std across frames of ``(N, F)`` features."""
    return float(feats.double().std(0).mean()) if len(feats) > 1 else 0.0


def report(trained: torch.nn.Module, fresh: torch.nn.Module, obs: dict[str, torch.Tensor], held_out: list[int]) -> dict:
    """The summary's ``feature_spread`` entry for a trained encoder and its fresh initialisation:
    the spread of the features (``relative``: below :data:`COLLAPSE_THRESHOLD` they are
    ``collapsed``) and of the L2-normalised features (``relative_direction``: below the threshold
    a constant offset dominates their direction, ``offset_dominated``, which a grown scale would
    otherwise hide and which a LayerNorm after a Linear layer, as SAC's trunk, does not remove)."""
    f, f0 = features(trained, obs), features(fresh, obs)
    s, s0 = spread(f), spread(f0)
    d, d0 = spread(torch.nn.functional.normalize(f, dim=1)), spread(torch.nn.functional.normalize(f0, dim=1))
    rel = s / s0 if s0 > 0 else float("inf")
    rel_dir = d / d0 if d0 > 0 else float("inf")
    return {"spread": round(s, 6), "fresh": round(s0, 6), "relative": round(rel, 4),
            "relative_direction": round(rel_dir, 4), "frames": len(f), "held_out_episodes": held_out,
            "on": "held-out episodes" if held_out else "training frames (fewer than 3 episodes)",
            "collapsed": bool(rel < COLLAPSE_THRESHOLD),
            "offset_dominated": bool(rel_dir < COLLAPSE_THRESHOLD)}
