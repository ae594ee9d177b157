"""Methods and their encoders, built from a :class:`~mmds.pretrain.trainer.PretrainConfig`.

Used by the trainer and by ``mmds eval --aux`` (which trains a method's losses jointly with SAC),
so both build exactly the same modules. ``--encoder auto`` picks each paper's encoder:

| method | auto encoder | why |
|---|---|---|
| a2c | sagan | A2C Table 2 (SAGAN discriminator with self-attention) |
| ddm | dissected, ``ddm`` trunks | DDM Appendix B.1 (per-modality 4-conv trunks, two branches) |
| dmr, curl, ae, deepmdp, random | conv4 | the 4-layer CNN of DMR [46] / DrQ / SAC-AE / CURL |

``--encoder got`` (the goal-guided transformer, nav datasets) applies to the methods that treat the
encoder as a black box: curl, ae, deepmdp and random (a2c's attention is sagan's, dmr and ddm build
conv trunks per modality).
"""

from __future__ import annotations

import dataclasses

import torch

from mmds.errors import MmdsError

AUTO_ENCODER = {"a2c": "sagan", "ddm": "ddm"}
DDM_TRUNKS = ("ddm", "conv4", "sagan")
GOT_METHODS = ("curl", "ae", "deepmdp", "random")


def method_table() -> dict:
    """name -> (method class, config class); importing each module only when used."""
    from mmds.pretrain.a2c import A2C, A2CConfig
    from mmds.pretrain.ae import AEConfig, AutoEncoder
    from mmds.pretrain.curl import CURL, CURLConfig
    from mmds.pretrain.ddm import DDM, DDMConfig
    from mmds.pretrain.deepmdp import DeepMDP, DeepMDPConfig
    from mmds.pretrain.dmr import DMR, DMRConfig

    return {"a2c": (A2C, A2CConfig), "curl": (CURL, CURLConfig), "ae": (AutoEncoder, AEConfig),
            "deepmdp": (DeepMDP, DeepMDPConfig), "dmr": (DMR, DMRConfig), "ddm": (DDM, DDMConfig)}


def resolve_encoder(method: str, encoder: str, no_attention: bool = False) -> str:
    """``--encoder`` for ``method`` (``auto`` -> the paper's), checked."""
    enc = AUTO_ENCODER.get(method, "conv4") if encoder == "auto" else encoder
    allowed = DDM_TRUNKS if method == "ddm" else ("conv4", "sagan") + (("got",) if method in GOT_METHODS else ())
    if enc not in allowed:
        raise MmdsError(f"--encoder {encoder!r} does not apply to {method}: choose auto, {', '.join(allowed)}")
    if no_attention and enc != "sagan":
        raise MmdsError(f"--no-attention removes sagan's self-attention layers; --encoder {enc} has none "
                        "(use --encoder sagan)")
    return enc


def method_config(cfg, encoder: str):
    """The method's config dataclass from ``--option``s, ``--lr`` and ``--batch-size`` (None: random)."""
    if cfg.method == "random":
        return None
    config_cls = method_table()[cfg.method][1]
    known = {f.name for f in dataclasses.fields(config_cls)}
    bad = sorted(set(cfg.options) - known)
    if bad:
        raise MmdsError(f"unknown {cfg.method} option {bad[0]!r}: choose from {', '.join(sorted(known))}")
    mcfg = config_cls(**cfg.options)
    if cfg.lr is not None:
        mcfg.lr = cfg.lr
    if cfg.batch_size is not None:
        mcfg.batch_size = cfg.batch_size
    if cfg.method == "a2c":
        mcfg.lr = mcfg.lr if mcfg.lr is not None else mcfg.default_lr(encoder)
        mcfg.attention = encoder == "sagan" and not cfg.no_attention  # what the encoder really has
    return mcfg


def build_method(cfg, streams: dict[str, int], rgb: list[str], image_size, action_dim: int, device,
                 n_frames: int | None = None):
    """(method module on ``device``, its config). ``streams``: feature -> input channels (stacked);
    ``rgb``: the RGB features among them; ``n_frames``: distinct training frames (A2C's queue cap)."""
    from mmds import encoders
    from mmds.encoders.inputs import IMAGENET

    arch = resolve_encoder(cfg.method, cfg.encoder, cfg.no_attention)
    mcfg = method_config(cfg, arch)
    kwargs = {"attention": False} if cfg.no_attention else {}
    if cfg.method == "dmr" and arch == "conv4":
        kwargs["fuse"] = True  # DMR's co-feature branch reads the concatenated modalities
    if cfg.method == "a2c":  # Table 1's Normalize of RGB, inside the encoder so that it is exported
        kwargs["input_norm"] = {k: IMAGENET for k in rgb}
    torch.manual_seed(cfg.seed)
    if cfg.method == "ddm":  # per-modality trunks of the chosen architecture, dissected
        enc = encoders.build("dissected", streams, image_size, trunk=arch)
    else:
        enc = encoders.build(arch, streams, image_size, **kwargs)
    if cfg.method == "random":
        from mmds.pretrain.random_encoder import RandomEncoder

        return RandomEncoder(enc).to(device), None
    cls = method_table()[cfg.method][0]
    if cfg.method == "a2c":
        return cls(enc, streams, rgb, mcfg, seed=cfg.seed, n_frames=n_frames).to(device), mcfg

    def build(sub_streams: dict[str, int], dim: int):  # a per-modality encoder with the co-feature's size
        sub = encoders.build(arch, sub_streams, image_size)
        if sub.feature_dim != dim:
            raise MmdsError(f"{cfg.method}: per-modality {arch} encoders give {sub.feature_dim}-d features, "
                            f"the co-feature encoder {dim}-d")
        return sub

    return cls(enc, mcfg, streams=streams, image_size=image_size, action_dim=action_dim, build=build).to(device), \
        mcfg
