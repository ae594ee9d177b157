"""``mmds pretrain``'s options (:class:`PretrainConfig`), built by :func:`mmds.config.from_dict` from the
command line, ``--config`` files and sweep files alike. Light (no torch): the CLI makes its options
from it."""

from __future__ import annotations

from dataclasses import dataclass

from mmds.config import check_fields, opt, to_dict
from mmds.errors import MmdsError, choose
from mmds.kinds import CSV, KV
from mmds.pretrain import registry

PRECISIONS = ("auto", "bf16", "fp32")


@dataclass
class PretrainConfig:
    """Options of ``mmds pretrain`` (the same names on the command line and in ``--config`` files);
    ``None``: the method's default (:mod:`mmds.pretrain.registry`)."""

    LABEL = "`mmds pretrain`"

    method: str = opt("a2c", registry.help_text(), argument=True)
    data: str = opt("", "A LeRobot v3 dataset folder (from `mmds collect`).")
    encoder: str = opt("auto", "Encoder architecture: auto (the method's paper encoder: a2c sagan, ddm its dissected "
                       "ddm trunks, others conv4), sagan (A2C Table 2, 512-d), conv4 (DrQ, 50-d per stream); ddm: "
                       "its trunk (ddm, conv4, sagan).")
    steps: int = opt(1000, "Gradient steps.", bounds=(0, 100_000_000))
    batch_size: int | None = opt(None, "Batch size (default: the method's, a2c 256).", bounds=(1, 1 << 20))
    lr: float | None = opt(None, "Learning rate (default: the method's, a2c 0.01 with sagan).", bounds=(0, 10))
    frame_stack: int = opt(3, "Frames stacked per observation.", bounds=(1, 64))
    streams: tuple[str, ...] | None = opt(None, "Comma-separated image features (default: all of the dataset's).",
                                          kind=CSV)
    out: str = opt("runs/pretrain", "Output folder (new, or with --resume).")
    resume: bool = opt(False, "Continue from DIR/checkpoint.pt, exactly.")
    seed: int = opt(0, "Seed of initialisation, sampling and augmentation.")
    device: str = opt("auto", "auto, cpu or cuda[:N].")
    checkpoint_every: int = opt(100, "Steps between checkpoints.", bounds=(1, None))
    log_every: int = opt(10, "Steps between logged metrics.", bounds=(1, None))
    no_attention: bool = opt(False, "A2C without its attention layers (the paper's ablation).")
    precision: str = opt("auto", "auto (bf16 autocast on CUDA, fp32 on CPU), bf16 or fp32.")
    compile: bool = opt(False, "torch.compile the method's loss (forward + backward graphs).")
    compile_backend: str = opt("inductor", "torch.compile backend (inductor; aot_eager needs no C compiler).")
    tensorboard: bool = opt(True, "Also log metrics to DIR/tensorboard.")
    options: dict = opt({}, "Method option key=value (repeatable), e.g. queue_size=4096, momentum=0.999, "
                        "temperature=0.07.", kind=KV, flag="--option")
    holdout: float = opt(0.1, "Fraction of episodes held out of training for the feature-spread check (0: train on "
                         "all).")

    def check(self) -> PretrainConfig:
        """Every mistake in the options themselves (the folders are checked by :func:`pretrain`)."""
        check_fields(self)
        methods = registry.names()
        if self.method not in methods:
            raise choose("method", self.method, methods)
        if not 0 <= self.holdout < 1:
            raise MmdsError(f"--holdout must be in [0, 1), got {self.holdout}")
        if self.precision not in PRECISIONS:
            raise MmdsError(f"unknown --precision {self.precision!r}: choose auto, bf16 or fp32")
        return self

    def to_dict(self) -> dict:
        return to_dict(self)
