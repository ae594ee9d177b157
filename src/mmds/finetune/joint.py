"""``mmds eval --aux METHOD``: a representation method's losses trained jointly with SAC.

DDM (Eq. 13: L_Q + L_pi + the DDM terms) and DMR (Algorithm 1) train their losses together with
SAC from the first step; that is their paper protocol. Here the method's module *is* the agent's
encoder: after each SAC update (whose critic loss trains the encoder, the actor seeing detached
features), one step of the method's own loss on the same replay batch (un-augmented: the method
augments as it does in pretraining) trains the encoder and the method's heads with the method's
optimiser settings (two Adam optimisers share the encoder, as in the DDM and DMR releases and
CURL; Eq. 13's single sum with unit weights would put both losses into one optimiser, where
their scales would matter: here ``--aux-weight`` scales the method's learning rate). The batch is
SAC's replay batch and DDM's masking is the environment's ``occlusion`` condition (the offline
``batch_size`` / ``mask_ratio`` options are refused). Two starting points:

* ``--encoder scratch --aux M``: the method and its paper encoder are built fresh on the
  environment's streams (the papers' protocol);
* ``--encoder RUN/encoder --aux M``: the method is restored from the ``mmds pretrain`` run the
  encoder was exported from (heads, momentum encoders, queues) and training continues online.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from mmds.checkpoint import load_checkpoint
from mmds.errors import MmdsError, choose
from mmds.pretrain import registry
from mmds.pretrain.build import build_method
from mmds.pretrain.config import PretrainConfig
from mmds.pretrain.registry import PretrainMethod

#: method options that only shape offline batches: jointly, the replay batch is SAC's (``--option
#: batch_size``) and DDM's masking is the environment's (``--condition occlusion``)
OFFLINE_ONLY = ("batch_size", "mask_ratio", "updates_per_batch")


def __getattr__(name: str) -> tuple[str, ...]:
    """``AUX_METHODS``: the registered methods that train jointly (:func:`mmds.pretrain.registry.aux_names`)."""
    if name == "AUX_METHODS":
        return registry.aux_names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _pretrain_config(method: str, options: dict, seed: int) -> PretrainConfig:
    return PretrainConfig(method=method, encoder="auto", options=dict(options), seed=seed)


def build_aux(method: str, source: Any, action_dim: int, options: dict, seed: int,
              device: torch.device | str) -> PretrainMethod:
    """The method module whose ``export_encoder()`` becomes the agent's encoder (see module doc);
    ``source``: the resolved ``--encoder`` (:class:`mmds.finetune.observe.Source`)."""
    aux = registry.aux_names()
    if method not in aux:
        raise choose("--aux method", method, aux)
    offline = sorted(set(options) & set(OFFLINE_ONLY))
    if offline:
        raise MmdsError(f"--aux-option {offline[0]} only applies to offline pretraining: jointly the batch is SAC's "
                        "(--option batch_size=...) and DDM's masking is the environment's (--condition occlusion)")
    rgb = [f for f, n in source.normalisation.items() if n["kind"] == "rgb"]
    if source.kind != "path":  # fresh: the method's own encoder on the environment's streams
        streams = {f: c * source.frame_stack for f, c in source.streams.items()}
        pcfg = _pretrain_config(method, options, seed)
        return build_method(pcfg, streams, rgb, (source.size, source.size), action_dim, device)[0]
    run = Path(source.path).parent
    if not (run / "checkpoint.pt").is_file() or not (run / "config.json").is_file():
        raise MmdsError(f"--aux: {run} holds no pretraining checkpoint.pt / config.json next to the encoder "
                        "(use --encoder scratch --aux METHOD to train the method jointly from the start)")
    resolved = json.loads((run / "config.json").read_text())
    # the resolved method config (e.g. A2C's queue as capped to the dataset) rebuilds the same modules
    pcfg = _pretrain_config(resolved["config"]["method"], resolved.get("method_config") or {}, seed)
    pcfg.encoder, pcfg.no_attention = resolved.get("encoder", resolved["config"]["encoder"]), \
        bool(resolved["config"].get("no_attention"))
    if pcfg.method != method:
        raise MmdsError(f"--aux {method}: {run} was pretrained with {pcfg.method}; pass --aux {pcfg.method}")
    if int(resolved["action_dim"]) != action_dim:
        raise MmdsError(f"--aux: {run} was pretrained with {resolved['action_dim']}-d actions, the task has "
                        f"{action_dim}")
    m = build_method(pcfg, resolved["streams"], rgb, tuple(resolved["image_size"]), action_dim, device)[0]
    m.load_state_dict(load_checkpoint(run / "checkpoint.pt", device)["model"])
    return m


def aux_optimizer(method: PretrainMethod, weight: float) -> torch.optim.Adam:
    """The method's own Adam. Adam is invariant to a loss's scale, so a loss weight would change
    nothing here: ``--aux-weight`` scales the method's learning rate instead."""
    return torch.optim.Adam(method.trainable(), lr=method.lr * weight)


def aux_step(method: PretrainMethod, opt: torch.optim.Optimizer, batch: dict, gen: torch.Generator,
             bf16: bool = False) -> float:
    """One step of the method's loss on ``batch`` (obs, next_obs, action, reward); returns the loss.
    ``bf16``: under bf16 autocast (as ``mmds pretrain --precision bf16``; weights stay float32)."""
    device = next(iter(batch["obs"].values())).device.type
    with torch.autocast(device, dtype=torch.bfloat16, enabled=bf16):
        loss, _ = method.loss(batch, gen)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    method.after_step()
    method.after_batch()  # each replay batch is used once
    return float(loss.item())
