"""Augmentations shared by the methods, applied to observation dicts ``{stream: (B, C, H, W)}``.

The same draw is applied to every stream of a sample (RGB, depth and events stay aligned).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def random_shift(obs: dict[str, torch.Tensor], pad: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """DrQ's random shift: replicate-pad by ``pad`` pixels, crop back at a random offset per sample
    (the same offset for every stream; non-image entries such as a goal pass through). Implemented with
    ``grid_sample`` at integer offsets."""
    x0 = next(v for v in obs.values() if v.dim() == 4)
    B, _, H, W = x0.shape
    shift = torch.randint(0, 2 * pad + 1, (B, 2), generator=gen).to(x0.device, torch.float32) - pad
    theta = torch.zeros(B, 2, 3, device=x0.device)
    theta[:, 0, 0] = theta[:, 1, 1] = 1.0
    theta[:, 0, 2] = 2 * shift[:, 0] / W  # normalised coordinates: 2 / W per pixel
    theta[:, 1, 2] = 2 * shift[:, 1] / H
    grid = F.affine_grid(theta, (B, 1, H, W), align_corners=False)
    return {k: F.grid_sample(x, grid, mode="nearest", padding_mode="border", align_corners=False)
            if x.dim() == 4 else x for k, x in obs.items()}


@torch.no_grad()
def ema_update(target: torch.nn.Module, online: torch.nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau online (parameters only)."""
    for pt, po in zip(target.parameters(), online.parameters(), strict=True):
        pt.mul_(1 - tau).add_(po.detach(), alpha=tau)
