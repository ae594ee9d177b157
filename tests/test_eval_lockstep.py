"""Evaluation in lockstep (issue 23): N episodes stepped together with one batched forward per step
give the returns of the sequential loop it replaced (one environment reused, a batch of one, the
unfolded encoder), episode by episode; a folded encoder computes what the parametrised one does, and
an encoder loaded without random initialisation is the exported one."""

from __future__ import annotations

import json
import tempfile

import numpy as np
import pytest
import torch

from mmds import encoders
from mmds.finetune.config import EVAL_SEED_OFFSET, EvalConfig
from mmds.finetune.seed_run import Features, SeedRun

TINY_SAC = {"batch_size": 16, "hidden": 32, "seed_steps": 8}


def _sequential(run: SeedRun, cond: str) -> list[float]:
    """The evaluation loop before lockstep, written out: one environment reset per episode, the
    encoder as exported (parametrised, batch of one)."""
    env = run.eval_envs[cond]
    feat = Features(run.source, run.finetune, run.device)
    if run.source.encoder is not None and not run.finetune:
        feat.encoder = run.source.encoder.eval()
    recurrent = getattr(run.agent, "recurrent", False)
    returns = []
    for j in range(run.cfg.eval_episodes):
        obs, _ = env.reset(seed=run.seed * 1000 + EVAL_SEED_OFFSET + j)
        row, ret, done = feat.observe(obs, True), 0.0, False
        state = run.agent.initial_state(1) if recurrent else None
        while not done:
            with torch.no_grad():
                if recurrent:
                    a, _, _, state = run.agent.act(feat.agent_input(row), deterministic=True, state=state)
                else:
                    a = run.agent.act(feat.agent_input(row), deterministic=True)
            a = (a[0] if isinstance(a, tuple) else a)[0].cpu().numpy()
            obs, r, term, trunc, _ = env.step(run.env_action(a))
            ret += float(r)
            done = term or trunc
            if not done:
                row = feat.observe(obs, False)
        returns.append(ret)
    return returns


@pytest.mark.parametrize("encoder,algo,options,batch", [
    ("state", "sac", {}, 1),
    ("state", "sac", {}, 3),
    ("random", "sac", {}, 1),  # a frozen conv4 (folded for inference)
    ("random", "sac", {}, 3),
    ("scratch", "sac", {}, 3),  # fine-tuned: the agent's own encoder in eval mode
    ("state", "ppo", {"gru": 16}, 3),  # recurrent: one state per episode, carried in the batch
])
def test_lockstep_evaluation_gives_the_sequential_returns(tmp_path, encoder, algo, options, batch):
    """``eval_batch=1``: the sequential loop's returns bit for bit (fresh environments reset with the
    same seeds, a folded encoder). Batched: the same episodes up to float rounding: a batched matmul /
    convolution rounds differently from a batch of one (actions within ~1e-7, conv4 features within
    4e-6), and the physics carries that into the returns (under 0.2% here)."""
    opts = TINY_SAC | options if algo == "sac" else {"hidden": 32, **options}
    cfg = EvalConfig(env="dmc:cartpole-balance", encoder=encoder, algo=algo, frames=160, seeds=1, eval_every=80,
                     eval_episodes=3, eval_batch=batch, size=64,
                     action_repeat=16, out=str(tmp_path / "run"), options=opts)
    from mmds.finetune.config import resolved

    cfg = resolved(cfg)
    torch.manual_seed(0)
    run = SeedRun(cfg, 0, tmp_path / "run" / "seed_0", None)
    run.evaluate(0)
    row = json.loads((tmp_path / "run" / "seed_0" / "metrics.jsonl").read_text().splitlines()[0])
    want = _sequential(run, cfg.eval_conditions[0])
    assert row["episodes"] == 3
    assert np.std(want) > 1e-3, "the episodes should differ (their seeds do)"
    if batch == 1:
        assert row["return_mean"] == float(np.mean(want)) and row["return_std"] == float(np.std(want))
    else:
        assert row["return_mean"] == pytest.approx(float(np.mean(want)), rel=2e-3)
        assert row["return_std"] == pytest.approx(float(np.std(want)), rel=0.1, abs=0.5)


@pytest.mark.parametrize("arch", ["conv4", "sagan"])
def test_a_folded_and_a_loaded_encoder_compute_the_exported_features(arch):
    torch.manual_seed(0)
    enc = encoders.build(arch, {"observation.images.fixed": 9}, (64, 64))
    x = {"observation.images.fixed": torch.rand(3, 9, 64, 64)}
    enc.train()
    enc(x)  # spectral norm's power iteration moves u, v in training mode
    with tempfile.TemporaryDirectory() as d:
        encoders.export(enc, d)
        loaded = encoders.load(d)  # built without random initialisation
    folded = encoders.fold(loaded)
    with torch.no_grad():
        want = enc.eval()(x)
        assert torch.equal(loaded(x), want)
        assert torch.equal(folded(x), want)
        assert torch.equal(loaded(x), want), "folding a copy must leave the original intact"
    assert not any(p.requires_grad for p in folded.parameters())
    from torch.nn.utils import parametrize

    assert not any(parametrize.is_parametrized(m) for m in folded.modules())
    assert (arch == "sagan") == any(parametrize.is_parametrized(m) for m in loaded.modules())
