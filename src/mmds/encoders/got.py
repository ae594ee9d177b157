"""``got``: the goal-guided transformer of GoT-SAC as Depth Matters §3 describes it.

Input: image streams ``{feature: (B, S*C, H, W)}`` in [0, 1] (RGB; depth clipped at 5 m and scaled
to [0, 1] by the observation path, invalid pixels 0) and the goal ``obs["observation.goal"]``
``(B, 2)`` = (distance m, bearing rad) in the robot frame. Output: the goal token's final
embedding ``(B, width)``, which feeds actor and critic.

    g      = MLP(distance / 10, bearing / pi)                 goal token (Algorithm 1, line 11)
    tokens = PatchEmbed(x) + position embeddings               16 x 20 patches of 128 x 160 -> 64
    h      = Transformer_2 blocks, 4 heads, width 256([g; tokens])[0]      (Algorithm 1, line 13)

Fusion (§3.4, Algorithm 2):

* ``early``: every stream's channels concatenated before patching, one linear patch embedding
  (16 x 20 x C -> 256; for RGB-D C = 4: 1280 -> 256, 327,936 parameters as in §4.3) -> 65 tokens;
* ``parallel``: RGB-like streams and depth streams patched and embedded separately, each plus a
  learnable modality-type embedding, concatenated -> 1 + 64 + 64 = 129 tokens;
* ``late``: each RGB patch's 960 values with its depth patch's mean (one scalar per stacked
  depth frame) appended, one linear embedding of the 961-vector -> 65 tokens.

A patch embedding is a linear map of the flattened patch; it is computed as the equivalent
convolution with kernel = stride = patch (the same parameters and values, one fused kernel).
``gray`` lists RGB streams turned into luminance (ITU-R 601, the paper's G-D / 4G-D variants)
inside the encoder, so datasets and environments keep RGB and the export carries the transform.
``rgb_noise`` (sigma = 0.05, §3.5) is added to RGB / gray inputs in training mode only.
The transformer is PyTorch's ``nn.TransformerEncoder`` (pre-norm, GELU, 4 x width feed-forward as
in ViT; scaled-dot-product attention with fused QKV inside), with a final LayerNorm.
"""

from __future__ import annotations

import math

import torch
from torch import nn

GOT_DEPTH_CLIP = 5.0  # m: GoT's depth input is clipped here, then scaled to [0, 1] (Depth Matters §3.5)

GOAL = "observation.goal"
GOAL_SCALE = (0.1, 1.0 / math.pi)  # distance / 10 m, bearing / pi: both about unit range
FUSIONS = ("early", "parallel", "late")
LUMA = (0.299, 0.587, 0.114)


def is_depth(feature: str) -> bool:
    return feature.endswith("_depth")


class GoTEncoder(nn.Module):
    """``forward(obs) -> (B, width)``; see the module docstring."""

    uses_goal = True
    channels_last = False  # the patch embedding is faster on contiguous inputs (SAC reads this)

    def __init__(self, streams: dict[str, int], image_size: tuple[int, int], fusion: str = "early",
                 patch: tuple[int, int] | list[int] | None = None, width: int = 256, blocks: int = 2, heads: int = 4,
                 gray: list[str] | tuple[str, ...] = (), rgb_noise: float = 0.05):
        super().__init__()
        if fusion not in FUSIONS:
            raise ValueError(f"fusion {fusion!r}: choose one of {', '.join(FUSIONS)}")
        H, W = image_size
        ph, pw = patch or (H // 8, W // 8)  # an 8 x 8 grid of patches: 16 x 20 at 128 x 160 (the paper's)
        if H % ph or W % pw:
            raise ValueError(f"image {H}x{W} is not a whole number of {ph}x{pw} patches (give a size divisible by 8)")
        self.streams, self.fusion, self.gray = list(streams), fusion, [f for f in gray if f in streams]
        self.rgb_noise = float(rgb_noise)
        # channels each stream contributes after the gray transform (3 per frame -> 1 per frame)
        self.channels = {f: (c // 3 if f in self.gray else c) for f, c in streams.items()}
        self.appearance = [f for f in self.streams if not is_depth(f)]
        self.depth = [f for f in self.streams if is_depth(f)]
        n = (H // ph) * (W // pw)
        size = (ph, pw)
        c_app = sum(self.channels[f] for f in self.appearance)
        c_dep = sum(self.channels[f] for f in self.depth)
        if fusion == "early":
            self.embed = nn.Conv2d(c_app + c_dep, width, size, stride=size)
        elif fusion == "parallel":
            if not (self.appearance and self.depth):
                raise ValueError("parallel fusion needs an RGB (or gray) stream and a depth stream")
            self.embed = nn.Conv2d(c_app, width, size, stride=size)
            self.embed_depth = nn.Conv2d(c_dep, width, size, stride=size)
            self.type_embed = nn.Parameter(torch.zeros(2, width))
        else:  # late: Linear([r_i, s_i]) = W_r r_i + W_s s_i + b
            if not (self.appearance and self.depth):
                raise ValueError("late fusion needs an RGB (or gray) stream and a depth stream")
            self.embed = nn.Conv2d(c_app, width, size, stride=size)
            self.embed_depth_stat = nn.Linear(c_dep, width, bias=False)
            self.pool = nn.AvgPool2d(size, stride=size)
        self.goal_mlp = nn.Sequential(nn.Linear(2, width), nn.GELU(), nn.Linear(width, width))
        self.register_buffer("goal_scale", torch.tensor(GOAL_SCALE), persistent=False)
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + n, width))
        layer = nn.TransformerEncoderLayer(width, heads, dim_feedforward=4 * width, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, blocks, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)
        self.register_buffer("luma", torch.tensor(LUMA).view(1, 3, 1, 1), persistent=False)
        self.feature_dim = width
        self.tokens = 1 + n * (2 if fusion == "parallel" else 1)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        if fusion == "parallel":
            nn.init.trunc_normal_(self.type_embed, std=0.02)

    def _appearance(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        xs = []
        for f in self.appearance:
            x = obs[f]
            if f in self.gray:  # (B, 3S, H, W) -> (B, S, H, W) luminance per frame
                b, c, h, w = x.shape
                x = (x.reshape(b, c // 3, 3, h, w) * self.luma.unsqueeze(1)).sum(2)
            xs.append(x)
        x = torch.cat(xs, 1)
        if self.training and self.rgb_noise > 0:
            x = x + self.rgb_noise * torch.randn_like(x)  # §3.5: Gaussian noise on the RGB stream
        return x

    def patch_tokens(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``(B, tokens - 1, width)`` patch embeddings (position and type embeddings not yet added)."""
        depth = torch.cat([obs[f] for f in self.depth], 1) if self.depth else None
        app = self._appearance(obs) if self.appearance else None
        if self.fusion == "early":
            x = torch.cat([t for t in (app, depth) if t is not None], 1)
            return self.embed(x).flatten(2).transpose(1, 2)
        rgb = self.embed(app).flatten(2).transpose(1, 2)
        if self.fusion == "parallel":
            d = self.embed_depth(depth).flatten(2).transpose(1, 2)
            return torch.cat([rgb + self.type_embed[0], d + self.type_embed[1]], 1)
        stat = self.pool(depth).flatten(2).transpose(1, 2)  # (B, 64, S): each patch's mean depth
        return rgb + self.embed_depth_stat(stat)

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        patches = self.patch_tokens(obs)
        goal = self.goal_mlp(obs[GOAL].float() * self.goal_scale).unsqueeze(1)
        pos = self.pos_embed
        if self.fusion == "parallel":  # one position per patch, shared by its RGB and depth tokens
            n = (pos.shape[1] - 1)
            pos = torch.cat([pos[:, :1], pos[:, 1:], pos[:, 1 : 1 + n]], 1)
        x = torch.cat([goal, patches], 1) + pos
        return self.norm(self.transformer(x)[:, 0])
