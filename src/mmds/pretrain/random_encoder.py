"""``random``: an untrained encoder, exported the same way (the probe's and evaluation's floor)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from torch import nn

from mmds.pretrain.registry import MethodBase, register_method

if TYPE_CHECKING:
    import torch

    from mmds.pretrain.build import BuildContext


def build_random(ctx: BuildContext) -> RandomEncoder:
    """The encoder as built, wrapped: nothing trains it."""
    return RandomEncoder(ctx.encoder())


@register_method("random", config=None, encoders=("conv4", "sagan", "got"),
                 help="untrained encoder, the floor", build=build_random)
class RandomEncoder(MethodBase, nn.Module):
    """The untrained encoder: no options, no parameters to train, so no steps and no loss."""

    batch_kind = "obs"
    batch_size = 256  # the loader's batch (recorded in config.json; none is drawn)
    lr = None

    def __init__(self, encoder: nn.Module):
        super().__init__()
        self.encoder = encoder

    def trainable(self) -> list[nn.Parameter]:
        return []  # nothing to train

    def loss(self, batch: dict[str, Any], generator: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        raise NotImplementedError("random trains nothing: the trainer takes no steps for it")

    def export_encoder(self) -> nn.Module:
        return self.encoder
