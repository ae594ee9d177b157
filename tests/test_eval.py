"""Online evaluation: SAC / PPO learn, gradient routing into encoders, every encoder kind, resume,
policies for `mmds collect`, report maths and errors."""

import itertools
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from mmds import encoders
from mmds.errors import MmdsError
from mmds.finetune import EvalConfig, evaluate
from mmds.finetune.report import iqm, stratified_bootstrap_ci

RGB, DEPTH = "observation.images.fixed", "observation.images.fixed_depth"
TINY_SAC = {"batch_size": 16, "hidden": 32, "seed_steps": 8}


def mmds_cli(*args):
    return subprocess.run([sys.executable, "-m", "mmds", *args], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A conv4 encoder exported as `mmds pretrain` does (RGB + depth, 3-frame stacks, 64x64)."""
    path = tmp_path_factory.mktemp("enc") / "a2c" / "encoder"
    torch.manual_seed(0)
    enc = encoders.build("conv4", {RGB: 9, DEPTH: 3}, (64, 64))
    encoders.export(enc, path, method="a2c", frame_stack=3,
                    normalisation={RGB: {"kind": "rgb", "scale": 1 / 255}, DEPTH: {"kind": "depth", "clip": 4.0}})
    return path


def _tiny(tmp_path, name, **kw):
    base = dict(env="dmc:cartpole-balance", frames=160, seeds=1, eval_every=80, eval_episodes=1, size=64,
                out=str(tmp_path / name), options=dict(TINY_SAC))
    return EvalConfig(**(base | kw))


def _returns(run, cond="normal", seed=0):
    rows = [json.loads(x) for x in (run / f"seed_{seed}" / "metrics.jsonl").read_text().splitlines()]
    return [(r["frame"], r["return_mean"]) for r in rows if r["condition"] == cond]


def test_sac_learns_cartpole_balance_from_state(tmp_path):
    s = evaluate(EvalConfig(encoder="state", algo="sac", env="dmc:cartpole-balance", frames=32000, seeds=1,
                            eval_every=16000, eval_episodes=2, out=str(tmp_path / "sac"),
                            options={"batch_size": 128, "hidden": 256, "seed_steps": 250}))
    curve = _returns(tmp_path / "sac")
    assert [f for f, _ in curve] == [0, 16000, 32000]
    # measured (2-vCPU VM, seeds 0 / 1 / 2): 287 -> 997, 422 -> 865, 408 -> 989; at 16k frames one seed in
    # three had not learnt yet (422 -> 383), which is why this runs 32k
    assert curve[-1][1] > curve[0][1] + 300, curve
    assert s["final_return"]["normal"][0] == curve[-1][1]
    run = tmp_path / "sac" / "seed_0"
    for name in ("metrics.csv", "train.jsonl", "curves.png", "policy/policy.json", "policy/actor.safetensors",
                 "critic.safetensors", "summary.json", "checkpoint.pt"):
        assert (run / name).is_file(), name
    cfg = json.loads((tmp_path / "sac" / "config.json").read_text())
    assert cfg["agent"]["batch_size"] == 128 and cfg["agent"]["critic_tau"] == 0.01 and "torch" in cfg["versions"]


def test_ppo_learns_cartpole_balance_from_state(tmp_path):
    evaluate(EvalConfig(encoder="state", algo="ppo", env="dmc:cartpole-balance", frames=40000, seeds=1,
                        eval_every=40000, eval_episodes=1, out=str(tmp_path / "ppo"),
                        options={"num_envs": 2, "rollout_steps": 125, "minibatch_size": 50, "hidden": 64,
                                 "lr": 1e-3}))
    train = [json.loads(x) for x in (tmp_path / "ppo" / "seed_0" / "train.jsonl").read_text().splitlines()]
    assert len(train) == 20 and train[-1]["frame"] == 40000  # 2 envs x 125 steps x 8 frames per update
    first, last = np.mean([r["return"] for r in train[:5]]), np.mean([r["return"] for r in train[-5:]])
    assert last > first + 50, (first, last)  # measured: 304 -> 391 (stochastic policy, training episodes)


def _snapshot(m):
    return {k: v.detach().clone() for k, v in m.state_dict().items()}


def _changed(before, m):
    return {k for k, v in m.state_dict().items() if not torch.equal(before[k], v)}


def test_sac_finetune_trains_the_encoder_through_the_critic_only():
    from mmds.finetune.sac import SAC, SACConfig

    torch.manual_seed(0)
    enc = encoders.build("conv4", {RGB: 3}, (32, 32))
    obs = {RGB: torch.rand(8, 3, 32, 32)}
    batch = (obs, torch.rand(8, 1) * 2 - 1, torch.rand(8), torch.ones(8), {RGB: torch.rand(8, 3, 32, 32)})
    gen = torch.Generator().manual_seed(0)
    agent = SAC(enc.feature_dim, 1, SACConfig(hidden=16, actor_update_every=1), enc)
    for g in agent.critic_opt.param_groups:  # only the actor (and alpha) may change anything
        g["lr"] = 0.0
    enc0, actor0 = _snapshot(agent.encoder), _snapshot(agent.actor)
    agent.update(*batch, gen=gen)
    assert _changed(enc0, agent.encoder) == set(), "the actor loss reached the encoder"
    assert _changed(actor0, agent.actor)
    agent2 = SAC(enc.feature_dim, 1, SACConfig(hidden=16, actor_update_every=1), enc)
    for g in agent2.actor_opt.param_groups:
        g["lr"] = 0.0
    enc0, target0 = _snapshot(agent2.encoder), _snapshot(agent2.critic_target)
    agent2.update(*batch, gen=gen)
    assert _changed(enc0, agent2.encoder) == set(enc0)  # every encoder tensor, through the critic
    assert _changed(target0, agent2.critic_target)  # by EMA only: it has no gradient
    assert all(not p.requires_grad and p.grad is None for p in agent2.critic_target.parameters())


@pytest.mark.parametrize("pixels", [False, True])
def test_sac_bf16_update_matches_fp32_within_one_percent(pixels):
    """bf16 autocast (encoder and hidden layers; outputs, losses and optimiser in float32): one
    update's losses within 1% of float32's from the same weights and batch; acting stays float32."""
    import copy

    from mmds.finetune.sac import SAC, SACConfig

    torch.manual_seed(0)
    enc = encoders.build("conv4", {RGB: 9}, (64, 64)) if pixels else None
    fp32 = SAC(50 if pixels else 100, 1, SACConfig(precision="fp32", actor_update_every=1), enc)
    bf16 = copy.deepcopy(fp32)
    bf16.cfg = SACConfig(precision="bf16", actor_update_every=1)
    bf16.set_precision(True)
    obs, nxt = ({RGB: torch.rand(64, 9, 64, 64)}, {RGB: torch.rand(64, 9, 64, 64)}) if pixels else \
        (torch.randn(64, 100), torch.randn(64, 100))
    batch = (obs, torch.rand(64, 1) * 2 - 1, torch.rand(64) * 10, torch.ones(64), nxt)
    one = {RGB: obs[RGB][:1]} if pixels else obs[:1]
    assert torch.equal(bf16.act(one, deterministic=True), fp32.act(one, deterministic=True))  # batch 1: fp32
    a = fp32.update(*batch, gen=torch.Generator().manual_seed(1))
    b = bf16.update(*batch, gen=torch.Generator().manual_seed(1))
    for k in ("critic_loss", "actor_loss"):
        assert b[k] == pytest.approx(a[k], rel=1e-2), k
    with pytest.raises(MmdsError, match="unknown precision 'fp8'"):
        SAC(100, 1, SACConfig(precision="fp8"))


def test_ppo_finetune_trains_the_encoder_through_the_value_loss_only():
    from mmds.finetune.ppo import PPO, PPOConfig

    torch.manual_seed(0)
    enc = encoders.build("conv4", {RGB: 3}, (32, 32))
    rng = np.random.default_rng(0)
    obs = {RGB: torch.rand(16, 3, 32, 32)}
    args = (obs, torch.randn(16, 2), torch.randn(16), torch.randn(16), torch.randn(16), rng)
    agent = PPO(enc.feature_dim, 2, PPOConfig(hidden=16, epochs=1, minibatch_size=16, value_coef=0.0), enc)
    enc0, pi0 = _snapshot(agent.encoder), _snapshot(agent.pi)
    agent.update(*args)
    assert _changed(enc0, agent.encoder) == set() and _changed(pi0, agent.pi)
    agent = PPO(enc.feature_dim, 2, PPOConfig(hidden=16, epochs=1, minibatch_size=16), enc)
    enc0 = _snapshot(agent.encoder)
    agent.update(*args)
    assert _changed(enc0, agent.encoder) == set(enc0)


def test_gae_matches_hand_computation():
    from mmds.finetune.ppo import PPO

    r = np.array([[1.0], [2.0], [3.0]], np.float32)
    v = np.array([[0.5], [1.0], [1.5]], np.float32)
    nv = np.array([[1.0], [1.5], [9.0]], np.float32)  # episode ends (time limit) after step 1
    disc = np.ones_like(r)
    done = np.array([[0.0], [1.0], [0.0]], np.float32)
    adv, ret = PPO.gae(r, disc, v, nv, done, gamma=0.9, lam=0.5)
    d2 = 3 + 0.9 * 9.0 - 1.5
    d1 = 2 + 0.9 * 1.5 - 1.0  # bootstraps from V(final obs), the trace is cut
    d0 = 1 + 0.9 * 1.0 - 0.5
    np.testing.assert_allclose(adv[:, 0], [d0 + 0.45 * d1, d1, d2], rtol=1e-6)
    np.testing.assert_allclose(ret, adv + v)


@pytest.mark.parametrize("kind", ["frozen", "finetune", "random", "scratch", "blind"])
def test_every_encoder_kind_runs_and_exports_a_policy(kind, exported, tmp_path):
    from mmds.record import CollectConfig, collect

    encoder = {"frozen": str(exported), "finetune": str(exported)}.get(kind, kind)
    mode = "finetune" if kind in ("finetune", "scratch") else "frozen"
    s = evaluate(_tiny(tmp_path, "run", encoder=encoder, mode=mode))
    seed_dir = tmp_path / "run" / "seed_0"
    assert [f for f, _ in _returns(tmp_path / "run")] == [0, 80, 160]
    info = json.loads((seed_dir / "summary.json").read_text())
    assert info["trained_encoder"] == (kind in ("finetune", "scratch")) and s["frames"] == 160
    if kind in ("frozen", "finetune"):  # frozen changes no encoder weight; finetune changes them
        before = encoders.load(exported).state_dict()
        after = encoders.load(seed_dir / "policy" / "encoder").state_dict()
        same = all(torch.equal(before[k], after[k]) for k in before)
        assert same == (kind == "frozen")
    collect(CollectConfig(out=str(tmp_path / "ds"), env="dmc:cartpole-balance", episodes=1, max_steps=5, size=64,
                          modalities=("rgb", "depth", "state"), policy=str(seed_dir / "policy")))
    assert (tmp_path / "ds" / "meta" / "info.json").is_file()


def test_finetune_with_the_pretraining_loss_kept_on(tmp_path):
    from mmds.pretrain import PretrainConfig, pretrain
    from mmds.record import CollectConfig, collect

    collect(CollectConfig(out=str(tmp_path / "ds"), env="dmc:cartpole-balance", episodes=2, max_steps=10, size=64,
                          modalities=("rgb", "depth", "state")))
    pre = pretrain(PretrainConfig(method="a2c", data=str(tmp_path / "ds"), encoder="conv4", steps=2, batch_size=8,
                                  out=str(tmp_path / "a2c"), options={"queue_size": 16}, tensorboard=False))
    enc = pre["encoder_path"]
    evaluate(_tiny(tmp_path, "aux", encoder=enc, mode="finetune", aux="a2c", frames=120, eval_every=120))
    rows = [json.loads(x) for x in (tmp_path / "aux" / "seed_0" / "train.jsonl").read_text().splitlines()]
    assert np.isfinite(rows[-1]["aux_loss"]) and rows[-1]["critic_loss"] > 0
    before = encoders.load(enc).state_dict()
    after = encoders.load(tmp_path / "aux" / "seed_0" / "policy" / "encoder").state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    with pytest.raises(MmdsError, match="--aux trains a method's losses jointly with SAC"):
        evaluate(_tiny(tmp_path, "aux2", encoder=enc, mode="frozen", aux="a2c"))
    with pytest.raises(MmdsError, match="was pretrained with a2c; pass --aux a2c"):
        evaluate(_tiny(tmp_path, "aux3", encoder=enc, mode="finetune", aux="ddm"))
    with pytest.raises(MmdsError, match="unknown --aux method 'bogus'"):
        evaluate(_tiny(tmp_path, "aux4", encoder="scratch", aux="bogus"))


def test_joint_protocol_from_scratch_trains_the_method_with_sac(tmp_path):
    """`--encoder scratch --aux ddm` (DDM Eq. 13): the dissected encoder starts fresh, the critic and
    the DDM losses both train it, the actor never does; under the occlusion condition (Table A4)."""
    from typer.testing import CliRunner

    from mmds.cli.app import app

    out = tmp_path / "joint"
    r = CliRunner().invoke(app, ["eval", "--encoder", "scratch", "--aux", "ddm", "--env", "dmc:cartpole-balance",
                                 "--modalities", "rgb,depth", "--condition", "occlusion", "--size", "64",
                                 "--frames", "120", "--seeds", "1", "--eval-every", "120", "--eval-episodes", "1",
                                 "--option", "batch_size=8", "--option", "hidden=32", "--option", "seed_steps=5",
                                 "--device", "cpu", "--out", str(out)])
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in (out / "seed_0" / "train.jsonl").read_text().splitlines()]
    assert np.isfinite(rows[-1]["aux_loss"]) and rows[-1]["critic_loss"] > 0
    enc = encoders.load(out / "seed_0" / "policy" / "encoder")
    assert enc.mmds_config["arch"] == "dissected" and enc.feature_dim == 100
    cfg = json.loads((out / "config.json").read_text())["config"]
    assert cfg["aux"] == "ddm" and cfg["condition"] == "occlusion"
    assert json.loads((out / "summary.json").read_text())["label"] == "scratch+ddm (sac)"


def test_joint_method_step_trains_encoder_and_heads_and_moves_its_targets():
    """One `--aux dmr` step (from scratch) changes Phi_c, the noise encoders and the heads, and moves
    the moving-average targets; offline-only options are refused."""
    from mmds.finetune.joint import aux_optimizer, aux_step, build_aux
    from mmds.finetune.observe import resolve

    source = resolve("scratch", ("rgb", "events"), ("fixed",), 36, 2, 1.0, 0)
    m = build_aux("dmr", source, 1, {}, 0, "cpu")
    assert m.export_encoder().fuse and m.cfg.lr == 1e-4
    before = {k: v.clone() for k, v in m.state_dict().items()}
    obs = {f: torch.rand(8, c * 2, 36, 36) for f, c in source.streams.items()}
    aux_step(m, aux_optimizer(m, 1.0), {"obs": obs, "next_obs": obs, "action": torch.rand(8, 1),
                                        "reward": torch.rand(8)}, torch.Generator())
    changed = {k.split(".")[0] for k, v in m.state_dict().items() if not torch.equal(before[k], v)}
    assert changed == {"co", "noise", "decoders", "transition", "reward", "co_target", "noise_target"}
    assert aux_optimizer(m, 0.5).param_groups[0]["lr"] == pytest.approx(5e-5)  # --aux-weight scales the lr
    with pytest.raises(MmdsError, match="--aux-option mask_ratio only applies to offline pretraining"):
        build_aux("ddm", source, 1, {"mask_ratio": 0.4}, 0, "cpu")


def test_seeds_in_parallel_processes_match_sequential_ones(tmp_path):
    s = evaluate(_tiny(tmp_path, "par", encoder="state", seeds=2, parallel=2, frames=80, eval_every=80))
    assert s["seeds"] == [0, 1] and len(s["final_return"]["normal"]) == 2
    evaluate(_tiny(tmp_path, "seq", encoder="state", seeds=1, seed=1, frames=80, eval_every=80))
    assert _returns(tmp_path / "par", seed=1) == _returns(tmp_path / "seq", seed=1)


def test_held_out_conditions_are_evaluated(tmp_path):
    evaluate(_tiny(tmp_path, "cond", encoder="random", eval_conditions=("normal", "midnight"), frames=80))
    assert {r for r in ("normal", "midnight") if _returns(tmp_path / "cond", r)} == {"normal", "midnight"}


def test_kill_9_then_resume_gives_the_uninterrupted_result(tmp_path):
    kw = ["--encoder", "state", "--env", "dmc:cartpole-balance", "--frames", "4000", "--seeds", "1",
          "--eval-every", "2000", "--eval-episodes", "1", "--checkpoint-every", "1000", "--device", "cpu",
          "--option", "batch_size=32", "--option", "hidden=32", "--option", "seed_steps=50"]
    straight = mmds_cli("eval", *kw, "--out", str(tmp_path / "a"))
    assert straight.returncode == 0, straight.stderr
    proc = subprocess.Popen([sys.executable, "-m", "mmds", "eval", *kw, "--out", str(tmp_path / "b")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    ckpt = tmp_path / "b" / "seed_0" / "checkpoint.pt"
    deadline = time.time() + 240
    while not ckpt.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert ckpt.exists() and not (tmp_path / "b" / "summary.json").exists()
    again = mmds_cli("eval", *kw, "--out", str(tmp_path / "b"), "--resume")
    assert again.returncode == 0, again.stderr
    assert _returns(tmp_path / "a") == _returns(tmp_path / "b")
    a = (tmp_path / "a" / "seed_0" / "policy" / "actor.safetensors").read_bytes()
    assert a == (tmp_path / "b" / "seed_0" / "policy" / "actor.safetensors").read_bytes()


def test_ppo_resumes_and_runs_extend(tmp_path):
    """PPO checkpoints after every update; --resume with more --frames continues a finished run."""
    kw = dict(encoder="state", algo="ppo", env="dmc:cartpole-balance", seeds=1, eval_every=10**6, eval_episodes=1,
              out=str(tmp_path / "ppo"), options={"num_envs": 2, "rollout_steps": 125, "minibatch_size": 125,
                                                  "hidden": 16, "epochs": 1})
    evaluate(EvalConfig(frames=2000, **kw))  # one update: 2 envs x 125 steps x 8 frames
    ck = torch.load(tmp_path / "ppo" / "seed_0" / "checkpoint.pt", weights_only=False)
    assert ck["frame"] == 2000 and ck["optim"]["updates"] == 1
    s = evaluate(EvalConfig(frames=4000, resume=True, **kw))
    train = [json.loads(x) for x in (tmp_path / "ppo" / "seed_0" / "train.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in train] == [2000, 4000] and s["frames"] == 4000
    assert [f for f, _ in _returns(tmp_path / "ppo")] == [0, 2000, 4000]


def test_iqm_and_stratified_bootstrap_against_hand_values():
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert iqm([10, 0, 100, 20]) == pytest.approx(15.0)  # middle two of 0, 10, 20, 100
    assert stratified_bootstrap_ci([np.full(5, 7.0)]) == (7.0, 7.0)
    x = np.array([0.0, 1.0, 5.0])
    exact = sorted(iqm(x[list(c)]) for c in itertools.product(range(3), repeat=3))  # all 27 resamples
    lo, hi = stratified_bootstrap_ci([x], reps=20000, seed=1)
    assert lo == pytest.approx(np.percentile(exact, 2.5, method="inverted_cdf"), abs=0.05)
    assert hi == pytest.approx(np.percentile(exact, 97.5, method="inverted_cdf"), abs=0.05)
    # strata: each task keeps its own seed count; a task of constants contributes exactly itself
    lo, hi = stratified_bootstrap_ci([np.array([1.0, 1.0]), np.array([3.0, 3.0])], reps=200)
    assert (lo, hi) == (pytest.approx(2.0), pytest.approx(2.0))


def test_report_of_two_runs(tmp_path):
    for name, enc in (("blind", "blind"), ("random", "random")):
        evaluate(_tiny(tmp_path, name, encoder=enc, frames=80, seeds=2, eval_every=80))
    r = mmds_cli("report", str(tmp_path / "blind"), str(tmp_path / "random"), "--out", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert [row["run"] for row in rep["rows"]] == ["blind (sac)", "random (frozen, sac)"]
    for row in rep["rows"]:
        assert row["seeds"] == 2 and row["mean"] == pytest.approx(np.mean(row["scores"]))
        assert row["iqm_ci_low"] <= row["iqm"] <= row["iqm_ci_high"]
    assert (tmp_path / "rep" / "curves.png").read_bytes()[:4] == b"\x89PNG"
    assert "IQM" in (tmp_path / "rep" / "report.md").read_text()


def test_eval_errors_are_one_line(tmp_path, exported):
    cases = [
        (dict(algo="td3"), "unknown algorithm"),
        (dict(encoder="random", mode="finetune"), "not trained: use --mode frozen"),
        (dict(encoder="nowhere"), "not an exported encoder folder"),
        (dict(seeds=0), "--seeds must be at least 1"),
        (dict(eval_conditions=("normal", "moonlight")), "moonlight"),
        (dict(env="dmc:cartpole-fly"), "cartpole-fly"),
        (dict(encoder=str(exported), modalities=("rgb",)), "does not match the encoder's streams"),
        (dict(options={"bogus": 1}), "--option: unknown option 'bogus' for sac"),
    ]
    for kw, msg in cases:
        with pytest.raises(MmdsError, match=msg):
            evaluate(EvalConfig(**({"out": str(tmp_path / "x")} | kw)))
        assert not (tmp_path / "x").exists(), kw
    r = mmds_cli("eval", "--frames", "lots", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "--frames: expected a frame count" in r.stderr and "Traceback" not in r.stderr
    r = mmds_cli("eval", "--encoder", str(exported), "--modalities", "rgb", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()
    r = mmds_cli("report", str(tmp_path), "--out", str(tmp_path / "rep"))
    assert r.returncode == 2 and "not a finished `mmds eval` run" in r.stderr
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    with pytest.raises(MmdsError, match="not empty"):
        evaluate(_tiny(tmp_path, "full", encoder="blind"))
    evaluate(_tiny(tmp_path, "done", encoder="blind", frames=8, eval_every=8))
    with pytest.raises(MmdsError, match="was run with a different --seed"):
        evaluate(_tiny(tmp_path, "done", encoder="blind", seed=5, resume=True))
