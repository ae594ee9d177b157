"""The method registry: listings derived from it, its refusals, and a method defined only in this
file (the toy) going through `mmds pretrain`, `mmds eval` (frozen and `--aux`) and `mmds report`."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from mmds import encoders
from mmds.errors import MmdsError
from mmds.finetune import EvalConfig, evaluate
from mmds.finetune.report import report
from mmds.pretrain import PretrainConfig, pretrain, registry
from mmds.pretrain.registry import MethodBase, PretrainMethod, register_method
from mmds.record import CollectConfig, collect

OURS = ("a2c", "dmr", "ddm", "curl", "ae", "deepmdp", "random")
TINY_SAC = {"batch_size": 16, "hidden": 32, "seed_steps": 8}


@dataclasses.dataclass
class ToyConfig:
    lr: float = 1e-3
    batch_size: int = 8
    side: int = 4  # the reconstructed frames' side


class Toy(MethodBase, nn.Module):
    """A tiny autoencoder: one linear decoder from the features to every stream pooled to side x side."""

    def __init__(self, encoder: nn.Module, cfg: ToyConfig, streams: dict[str, int], **_: object):
        super().__init__()
        self.cfg, self.encoder, self.streams = cfg, encoder, dict(streams)
        self.decoder = nn.Linear(encoder.feature_dim, sum(streams.values()) * cfg.side ** 2)

    def trainable(self) -> list[nn.Parameter]:
        return list(self.parameters())

    def loss(self, batch: dict, generator: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        obs = batch["obs"]
        target = torch.cat([F.adaptive_avg_pool2d(obs[k], self.cfg.side).flatten(1) for k in self.streams], 1)
        loss = F.mse_loss(self.decoder(self.encoder(obs)), target)  # ||D(f(o)) - pool(o)||^2
        return loss, {"loss": loss.item()}

    def export_encoder(self) -> nn.Module:
        return self.encoder


TOY = dict(config=ToyConfig, encoders=("conv4",), aux=True, help="toy autoencoder of the registry's tests")


@pytest.fixture
def toy():
    """The toy, registered with the decorator for one test only (other tests never see it)."""
    register_method("toy", **TOY)(Toy)
    yield registry.get("toy")
    registry.unregister("toy")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("reg") / "ds"
    collect(CollectConfig(out=str(root), episodes=3, max_steps=20, size=32, modalities=("rgb", "depth", "state")))
    return root


def test_registry_lists_our_methods_in_order_and_derives_the_rest():
    from mmds.finetune.joint import AUX_METHODS
    from mmds.pretrain import METHODS

    assert registry.names() == OURS == METHODS == tuple(e.name for e in registry.entries())
    assert AUX_METHODS == registry.aux_names() == OURS[:-1]
    text = registry.help_text()
    assert "\n" not in text and all(f"{name} (" in text for name in OURS)
    for e in registry.entries():  # what the CLI reads from the sources is what the modules register
        assert registry.declared(e.module.rpartition(".")[2]) is not None
        assert (e.name, e.aux, e.help) in registry.declared(e.module.rpartition(".")[2])
    got = {e.name: (e.auto_encoder, e.encoders) for e in registry.entries()}
    assert got["a2c"] == ("sagan", ("conv4", "sagan")) and got["ddm"] == ("ddm", ("ddm", "conv4", "sagan"))
    assert got["curl"] == ("conv4", ("conv4", "sagan", "got")) and got["random"][1] == ("conv4", "sagan", "got")


def test_the_cli_help_lists_the_methods_without_loading_torch():
    code = ("import sys; from typer.main import get_command; from mmds.cli import app; "
            "cmds = get_command(app).commands; method = cmds['pretrain'].params[0].help; "
            "aux = next(p.help for p in cmds['eval'].params if p.name == 'aux'); "
            "assert 'torch' not in sys.modules; print(method); print(aux)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    method, aux = r.stdout.splitlines()
    assert method == registry.help_text() and "SAC (a2c, dmr, ddm, curl, ae, deepmdp). With" in aux


def test_unknown_method_and_a_second_registration_are_refused(toy, data, tmp_path):
    with pytest.raises(MmdsError) as e:
        pretrain(PretrainConfig(method="bogus", data=str(data), out=str(tmp_path / "x")))
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("unknown method 'bogus'") and all(n in msg for n in (*OURS, "toy"))
    with pytest.raises(MmdsError, match="unknown method 'bogus'"):
        registry.get("bogus")
    with pytest.raises(MmdsError, match=r"'toy' is already registered \(by .*test_pretrain_registry\)"):
        register_method("toy", **TOY)(Toy)
    with pytest.raises(MmdsError, match=r"'a2c' is already registered \(by mmds\.pretrain\.a2c\)"):
        register_method("a2c", **TOY)(Toy)
    with pytest.raises(MmdsError, match="auto_encoder 'conv4' is not among"):
        register_method("toy2", **dict(TOY, encoders=("sagan",)))(Toy)
    with pytest.raises(MmdsError, match="--encoder 'sagan' does not apply to toy: choose auto, conv4"):
        pretrain(PretrainConfig(method="toy", encoder="sagan", data=str(data), out=str(tmp_path / "y")))
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_a_method_of_one_file_pretrains_evaluates_and_reports(toy, data, tmp_path):
    assert registry.names() == (*OURS, "toy") and registry.aux_names()[-1] == "toy"
    s = pretrain(PretrainConfig(method="toy", data=str(data), steps=6, frame_stack=2, log_every=2,
                                out=str(tmp_path / "toy"), tensorboard=False))
    assert s["method"] == "toy" and s["encoder"] == "conv4" and s["steps"] == 6 and np.isfinite(s["final"]["loss"])
    resolved = json.loads((tmp_path / "toy" / "config.json").read_text())
    assert resolved["method_config"] == dataclasses.asdict(ToyConfig()) and resolved["loader"]["batch_size"] == 8
    assert len((tmp_path / "toy" / "metrics.jsonl").read_text().splitlines()) == 3
    enc = encoders.load(tmp_path / "toy" / "encoder")
    assert enc.mmds_config["method"] == "toy" and "relative" in s["feature_spread"]

    tiny = dict(env="dmc:cartpole-swingup", frames=160, seeds=1, eval_every=80, eval_episodes=1, size=32,
                options=dict(TINY_SAC), device="cpu")
    frozen = evaluate(EvalConfig(encoder=str(tmp_path / "toy" / "encoder"), out=str(tmp_path / "frozen"), **tiny))
    joint = evaluate(EvalConfig(encoder="scratch", aux="toy", out=str(tmp_path / "joint"), **tiny))
    assert frozen["label"] == "toy (frozen, sac)" and joint["label"] == "scratch+toy (sac)"
    rows = [json.loads(x) for x in (tmp_path / "joint" / "seed_0" / "train.jsonl").read_text().splitlines()]
    assert np.isfinite(rows[-1]["aux_loss"])
    rep = report([tmp_path / "frozen", tmp_path / "joint"], tmp_path / "report", reps=200)
    assert [r["run"] for r in rep["rows"]] == ["toy (frozen, sac)", "scratch+toy (sac)"]
    assert (tmp_path / "report" / "report.md").is_file()


def test_build_checks_the_protocol(toy):
    from mmds.pretrain.build import build_method

    m, mcfg = build_method(PretrainConfig(method="toy", options={"side": 2}), {"observation.images.fixed": 3},
                           ["observation.images.fixed"], (32, 32), 1, "cpu")
    assert isinstance(m, PretrainMethod) and mcfg == ToyConfig(side=2) and m.lr == 1e-3
    assert (m.batch_kind, m.updates_per_batch, m.mask_ratio, tuple(m.notes)) == ("obs", 1, 0.0, ())

    class Broken(nn.Module):  # no trainable / loss / export_encoder
        def __init__(self, *a, **k):
            super().__init__()

    register_method("broken", config=None, encoders=("conv4",), help="a class without the protocol")(Broken)
    try:
        with pytest.raises(TypeError, match="every member of mmds.pretrain.registry.PretrainMethod"):
            build_method(PretrainConfig(method="broken"), {"observation.images.fixed": 3}, [], (32, 32), 1, "cpu")
    finally:
        registry.unregister("broken")
