"""``dissected``: DDM's encoder — one trunk per modality, each split into consistent and
inconsistent features, merged per modality and concatenated (DDM Sec. 3.2, Eq. 10).

For every stream i: z^i = trunk_i(o^i) (a ``trunk`` encoder, conv4 or sagan, on that stream
alone); z_bar^i = C_i(z^i), z_hat^i = U_i(z^i) (two linear branches of ``feature_dim``);
z_tilde^i = z_bar^i + z_hat^i (Eq. 10). ``forward`` returns the DDM state
z = [z_tilde^1, ..., z_tilde^d] ``(B, d x feature_dim)``; :meth:`parts` returns the pieces.
"""

from __future__ import annotations

import torch
from torch import nn

from mmds.encoders import module_key


class DissectedEncoder(nn.Module):
    def __init__(self, streams: dict[str, int], image_size: tuple[int, int], trunk: str = "conv4",
                 feature_dim: int = 50):
        super().__init__()
        from mmds import encoders

        if len(streams) < 2:
            from mmds.errors import MmdsError

            raise MmdsError(f"DDM needs at least 2 modalities (image streams); got {list(streams)}")
        self.streams = list(streams)
        self.trunks = nn.ModuleDict({module_key(k): encoders.build(trunk, {k: c}, image_size)
                                     for k, c in streams.items()})
        self.consistent = nn.ModuleDict({module_key(k): nn.Linear(self.trunks[module_key(k)].feature_dim, feature_dim)
                                         for k in streams})
        self.inconsistent = nn.ModuleDict({module_key(k): nn.Linear(self.trunks[module_key(k)].feature_dim, feature_dim)
                                           for k in streams})
        self.part_dim = feature_dim
        self.feature_dim = feature_dim * len(streams)

    def parts(self, obs: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        """({stream: z_bar (B, F)}, {stream: z_hat (B, F)})."""
        zb, zh = {}, {}
        for k in self.streams:
            z = self.trunks[module_key(k)]({k: obs[k]})
            zb[k], zh[k] = self.consistent[module_key(k)](z), self.inconsistent[module_key(k)](z)
        return zb, zh

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        zb, zh = self.parts(obs)
        return torch.cat([zb[k] + zh[k] for k in self.streams], dim=1)  # Eq. 10, concatenated
