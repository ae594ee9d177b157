"""A2C: attention-augmented contrastive learning (MoCo-style), on the dataset's image streams.

Two augmented views of each sampled observation go through the query encoder theta_q and the
momentum key encoder theta_k; keys of past batches fill a queue of negatives.

    q = theta_q(aug1(o)), k+ = sg(theta_k(aug2(o)))                   (the encoders' own outputs)
    L = -log exp(q . k+ / t) / sum_{i=0..K} exp(q . k_i / t)          (Eq. 1; q, k L2-normalised
                                                                      and a temperature t as in MoCo [17])
    theta_k <- gamma theta_k + (1 - gamma) theta_q                    (momentum update, Sec. 3.1.1)

Only theta_q receives gradients. Eq. 1 compares the encoders' outputs directly (MoCo v1, which
A2C follows); ``projection_dim > 0`` adds a linear projection head (MoCo v2 style) on both sides.
Augmentations (Table 1): horizontal and vertical flips (p = 0.5), random resized crop (scale
0.2–1), random grayscale (p = 0.2), colour jitter (0.4, 0.4, 0.4, 0.1) on RGB only; geometric
ones are drawn once per view and applied to every aligned stream (RGB, depth, events) alike.
Table 1's last transform, the ImageNet ``Normalize`` of RGB, is deterministic: it is part of the
encoder (``input_norm``, built by the trainer), so the exported query encoder applies it too.
Queued keys of the query's own dataset frame are masked out of the negatives (they are false
negatives: a small dataset's queue soon holds older keys of every frame), and the queue never
holds more keys than the dataset has distinct frames. Views are drawn once per batch and kept for
its updates (Sec. 3.1.1: each image is augmented twice and the pair stored). Defaults from Sec. 4: batch 256, Adam with
learning rate 0.01, each batch used for ten updates. ``attention=False`` is the paper's
"attention-removed A2C".
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from mmds.encoders.inputs import IMAGENET
from mmds.pretrain.registry import MethodBase, register_method

if TYPE_CHECKING:
    from mmds.pretrain.build import BuildContext


@dataclass
class A2CConfig:
    lr: float | None = None  # None: the paper's 0.01 for sagan, 1e-3 for conv4 (docs/pretrain.md)
    batch_size: int = 256
    updates_per_batch: int = 10
    queue_size: int = 4096  # K - 1 negatives (MoCo uses 65536 on ImageNet; our datasets are small)
    momentum: float = 0.999  # gamma
    temperature: float = 0.07
    projection_dim: int = 0  # 0: Eq. 1 on the encoder's own output
    attention: bool | None = None  # recorded: whether the encoder has self-attention (sagan only)
    crop_scale: tuple[float, float] = (0.2, 1.0)

    @staticmethod
    def default_lr(encoder: str) -> float:
        """Sec. 4.4's 0.01 trains the spectrally normalised SAGAN encoder; conv4 (no spectral
        normalisation) diverges at it (weights grow 10^5x in 200 steps), so it uses Adam's 1e-3."""
        return 0.01 if encoder == "sagan" else 1e-3


def build_a2c(ctx: BuildContext) -> A2C:
    """Table 1's Normalize of RGB inside the encoder (so that it is exported), the lr for the
    encoder, whether the encoder really has attention, and the queue capped at the training frames."""
    cfg = ctx.config
    cfg.lr = cfg.lr if cfg.lr is not None else cfg.default_lr(ctx.arch)
    cfg.attention = ctx.arch == "sagan" and not ctx.cfg.no_attention  # what the encoder really has
    encoder = ctx.encoder(input_norm={k: IMAGENET for k in ctx.rgb})
    return A2C(encoder, ctx.streams, ctx.rgb, cfg, seed=ctx.seed, n_frames=ctx.n_frames)


@register_method("a2c", config=A2CConfig, encoders=("conv4", "sagan"), auto_encoder="sagan", aux=True,
                 help="A2C, attention-augmented MoCo contrast, Table 1 augmentations; paper encoder sagan",
                 build=build_a2c)
class A2C(MethodBase, nn.Module):
    """Query and momentum key encoders, the queue of negatives and Eq. 1 (see the module docstring)."""

    batch_kind = "obs"

    def __init__(self, encoder: nn.Module, streams: dict[str, int], rgb_streams: list[str], cfg: A2CConfig,
                 seed: int = 0, n_frames: int | None = None):
        super().__init__()
        self.cfg, self.streams, self.rgb_streams = cfg, dict(streams), list(rgb_streams)
        self.notes: list[str] = []
        self._last_keys: torch.Tensor | None = None  # the last batch's keys, and their dataset frames
        self._last_index: torch.Tensor | None = None
        if n_frames is not None and cfg.queue_size > n_frames:
            self.notes.append(f"a2c: queue_size {cfg.queue_size} is more than the {n_frames} distinct training frames "
                              f"(keys of the positive's own frame would be negatives): capped at {n_frames}")
            cfg.queue_size = n_frames
        self.encoder_q = encoder
        dim = cfg.projection_dim or encoder.feature_dim
        self.head_q = nn.Linear(encoder.feature_dim, dim) if cfg.projection_dim else nn.Identity()
        self.encoder_k = copy.deepcopy(encoder).requires_grad_(False)
        self.head_k = copy.deepcopy(self.head_q).requires_grad_(False)
        gen = torch.Generator().manual_seed(seed)
        queue = F.normalize(torch.randn(cfg.queue_size, dim, generator=gen), dim=1)
        self.register_buffer("queue", queue)
        self.register_buffer("queue_frame", torch.full((cfg.queue_size,), -1, dtype=torch.long))  # -1: none
        self.register_buffer("queue_ptr", torch.zeros(1, dtype=torch.long))
        self._views_of = None

    @property
    def updates_per_batch(self) -> int:
        return self.cfg.updates_per_batch

    def trainable(self) -> list[nn.Parameter]:
        return list(self.encoder_q.parameters()) + list(self.head_q.parameters())

    # ---- augmentations (Table 1), the same geometry for every stream of a view --------------
    def augment(self, obs: dict[str, torch.Tensor], gen: torch.Generator) -> dict[str, torch.Tensor]:
        any_x = next(iter(obs.values()))
        B, _, H, W = any_x.shape
        dev = any_x.device
        scale = torch.empty(B).uniform_(*self.cfg.crop_scale, generator=gen)
        log_r = torch.empty(B).uniform_(math.log(3 / 4), math.log(4 / 3), generator=gen)
        ratio = torch.exp(log_r)
        # torchvision's RandomResizedCrop: area = scale * H * W with aspect w / h = ratio, in pixels
        sw = torch.sqrt(scale * ratio * H / W).clamp(max=1.0)  # crop width / image width
        sh = torch.sqrt(scale / ratio * W / H).clamp(max=1.0)
        cx = (torch.rand(B, generator=gen) * 2 - 1) * (1 - sw)
        cy = (torch.rand(B, generator=gen) * 2 - 1) * (1 - sh)
        flip_x = torch.where(torch.rand(B, generator=gen) < 0.5, -1.0, 1.0)
        flip_y = torch.where(torch.rand(B, generator=gen) < 0.5, -1.0, 1.0)
        theta = torch.zeros(B, 2, 3)
        theta[:, 0, 0], theta[:, 0, 2] = sw * flip_x, cx
        theta[:, 1, 1], theta[:, 1, 2] = sh * flip_y, cy
        grid = F.affine_grid(theta.to(dev), (B, 1, H, W), align_corners=False)
        gray = torch.rand(B, generator=gen) < 0.2
        jitter = torch.empty(B, 4).uniform_(-1, 1, generator=gen) * torch.tensor([0.4, 0.4, 0.4, 0.1])
        out = {}
        for k, x in obs.items():
            y = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
            if k in self.rgb_streams:
                y = self._colour(y, gray.to(dev), jitter.to(dev))
            out[k] = y
        return out

    @staticmethod
    def _colour(x: torch.Tensor, gray: torch.Tensor, jitter: torch.Tensor) -> torch.Tensor:
        """Table 1's order: random grayscale, then colour jitter (brightness, contrast, saturation,
        hue; each clamped to [0, 1] as torchvision's adjust_* do), on stacked RGB frames
        (B, 3S, H, W) in [0, 1] (the encoder normalises them afterwards)."""
        B, C, H, W = x.shape
        f = x.view(B, C // 3, 3, H, W)
        f = torch.where(gray.view(B, 1, 1, 1, 1), _gray(f).expand_as(f), f)  # RandomGrayscale
        b, c, s, h = (jitter[:, i].view(B, 1, 1, 1, 1) for i in range(4))
        f = (f * (1 + b)).clamp(0, 1)  # brightness
        mean = _gray(f).mean(dim=(3, 4), keepdim=True)
        f = ((f - mean) * (1 + c) + mean).clamp(0, 1)  # contrast: towards the grayscale mean
        g = _gray(f)
        f = ((f - g) * (1 + s) + g).clamp(0, 1)  # saturation: towards the current image's grayscale
        f = _hue_rotate(f, h * torch.pi * 2).clamp(0, 1)  # hue in fractions of the colour circle
        return f.reshape(B, C, H, W)

    # ---- the loss ---------------------------------------------------------------------------
    def loss(self, batch: dict, gen: torch.Generator) -> tuple[torch.Tensor, dict]:
        if self._views_of is not batch["obs"]:  # Sec. 3.1.1: each image augmented twice, the pair kept
            self._views = (self.augment(batch["obs"], gen), self.augment(batch["obs"], gen))  # for its updates
            self._views_of = batch["obs"]
        view_q, view_k = self._views
        q = F.normalize(self.head_q(self.encoder_q(view_q)), dim=1)
        with torch.no_grad():
            k = F.normalize(self.head_k(self.encoder_k(view_k)), dim=1)
        l_pos = (q * k).sum(1, keepdim=True)  # (B, 1): q . k+
        l_neg = q @ self.queue.clone().T  # (B, K-1)
        index = batch.get("index")  # dataset frame of each sample: a queued key of the same frame is no negative
        if index is not None:
            l_neg = l_neg.masked_fill(index.to(q.device)[:, None] == self.queue_frame[None], float("-inf"))
        logits = torch.cat([l_pos, l_neg.to(l_pos.dtype)], dim=1) / self.cfg.temperature
        labels = torch.zeros(len(q), dtype=torch.long, device=q.device)
        loss = F.cross_entropy(logits, labels)  # Eq. 1
        self._last_keys = k
        self._last_index = index.to(q.device) if index is not None else torch.full((len(q),), -1, device=q.device)
        acc = (logits.argmax(1) == 0).float().mean()
        return loss, {"loss": loss.item(), "contrastive_acc": acc.item()}

    @torch.no_grad()
    def after_step(self) -> None:
        m = self.cfg.momentum  # theta_k <- gamma theta_k + (1 - gamma) theta_q
        for pk, pq in zip(list(self.encoder_k.parameters()) + list(self.head_k.parameters()),
                          list(self.encoder_q.parameters()) + list(self.head_q.parameters()), strict=True):
            pk.mul_(m).add_(pq.detach(), alpha=1 - m)

    def gather_batch(self, gather: Callable[[torch.Tensor], torch.Tensor]) -> None:
        """torchrun: every process's keys (and their frames) go into every queue (MoCo's all-gather)."""
        if self._last_keys is not None:
            self._last_keys, self._last_index = gather(self._last_keys), gather(self._last_index)

    @torch.no_grad()
    def after_batch(self) -> None:
        """Push the batch's keys into the queue (once per batch, after its updates)."""
        k = self._last_keys
        n, K = len(k), len(self.queue)
        ptr = int(self.queue_ptr)
        idx = (torch.arange(n, device=k.device) + ptr) % K
        self.queue[idx] = k.to(self.queue.dtype)  # keys are bf16 under autocast; the queue stays fp32
        self.queue_frame[idx] = self._last_index.long()
        self.queue_ptr[0] = (ptr + n) % K

    def export_encoder(self) -> nn.Module:
        return self.encoder_q


def _gray(f: torch.Tensor) -> torch.Tensor:
    """ITU-R 601 luma of (B, S, 3, H, W) frames, (B, S, 1, H, W) (torchvision's rgb_to_grayscale)."""
    return (0.299 * f[:, :, 0] + 0.587 * f[:, :, 1] + 0.114 * f[:, :, 2]).unsqueeze(2)


def _hue_rotate(f: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate hue by ``angle`` radians in YIQ space (a linear, differentiable hue shift)."""
    y = 0.299 * f[:, :, 0] + 0.587 * f[:, :, 1] + 0.114 * f[:, :, 2]
    i = 0.596 * f[:, :, 0] - 0.274 * f[:, :, 1] - 0.322 * f[:, :, 2]
    q = 0.211 * f[:, :, 0] - 0.523 * f[:, :, 1] + 0.312 * f[:, :, 2]
    cos, sin = torch.cos(angle[:, :, 0]), torch.sin(angle[:, :, 0])
    i, q = i * cos - q * sin, i * sin + q * cos
    r = y + 0.956 * i + 0.621 * q
    g = y - 0.272 * i - 0.647 * q
    b = y - 1.106 * i + 1.703 * q
    return torch.stack([r, g, b], dim=2)
