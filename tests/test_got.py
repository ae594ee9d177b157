"""The GoT encoder (Depth Matters §3): token counts and patch-embedding sizes of every fusion and modality
variant, gradient routing in SAC, the export round trip through the evaluation's observation path, and
GoT-SAC / PPO on nav:pointgoal end to end (eval, report, collect with the trained policy, pretraining)."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

import mmds
from mmds import encoders
from mmds.encoders.got import GOAL
from mmds.finetune import EvalConfig, evaluate

RGB, DEPTH = "observation.images.head", "observation.images.head_depth"
TINY = {"batch_size": 8, "hidden": 32, "seed_steps": 4}


def _obs(streams, b=4, hw=(128, 160)):
    torch.manual_seed(1)
    o = {k: torch.rand(b, c, *hw) for k, c in streams.items()}
    o[GOAL] = torch.tensor([[3.0, 0.5]] * b)
    return o


#: (variant, streams, fusion, gray, tokens, patch-embedding parameters): Depth Matters §3.2-3.4, §4.3
VARIANTS = [
    ("RGB-D early", {RGB: 3, DEPTH: 1}, "early", False, 65, 1280 * 256 + 256),  # 327,936 (§4.3)
    ("4RGB", {RGB: 12}, "early", False, 65, 3840 * 256 + 256),  # 983,296 (§4.3)
    ("G-D", {RGB: 3, DEPTH: 1}, "early", True, 65, 640 * 256 + 256),
    ("4G-D", {RGB: 12, DEPTH: 4}, "early", True, 65, 2560 * 256 + 256),
    ("4RGB-D", {RGB: 12, DEPTH: 4}, "early", False, 65, 5120 * 256 + 256),
    ("RGB-D parallel", {RGB: 3, DEPTH: 1}, "parallel", False, 129, (960 + 320) * 256 + 2 * 256),
    ("RGB-D late", {RGB: 3, DEPTH: 1}, "late", False, 65, 961 * 256 + 256),
]


@pytest.mark.parametrize("name,streams,fusion,gray,tokens,params", VARIANTS, ids=[v[0] for v in VARIANTS])
def test_every_variant_builds_with_the_papers_tokens_and_trains_sac(name, streams, fusion, gray, tokens, params):
    from mmds.finetune.sac import SAC, SACConfig

    torch.manual_seed(0)
    enc = encoders.build("got", streams, (128, 160), fusion=fusion, gray=[RGB] if gray else [])
    assert enc.tokens == tokens and enc.feature_dim == 256
    emb = [m for n, m in enc.named_children() if n.startswith("embed")]
    assert sum(p.numel() for m in emb for p in m.parameters()) == params
    blocks = enc.transformer.layers
    assert len(blocks) == 2 and blocks[0].self_attn.num_heads == 4 and blocks[0].self_attn.embed_dim == 256
    agent = SAC(256, 2, SACConfig(hidden=16, batch_size=4, actor_update_every=1, shift_pad=0, grad_clip=1.0), enc)
    obs, nxt = _obs(streams), _obs(streams)
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    m = agent.update(obs, torch.rand(4, 2) * 2 - 1, torch.rand(4), torch.ones(4), nxt,
                     gen=torch.Generator().manual_seed(0))
    assert np.isfinite(m["critic_loss"]) and np.isfinite(m["actor_loss"])
    changed = {k for k, v in enc.state_dict().items() if not torch.equal(before[k], v)}
    assert {k.split(".")[0] for k in changed} >= {"embed", "goal_mlp", "pos_embed", "transformer", "norm"}


def test_the_goal_token_reads_the_goal_and_the_critic_alone_trains_the_encoder():
    from mmds.finetune.sac import SAC, SACConfig

    torch.manual_seed(0)
    enc = encoders.build("got", {RGB: 3, DEPTH: 1}, (128, 160)).eval()
    o = _obs({RGB: 3, DEPTH: 1})
    o2 = dict(o, **{GOAL: torch.tensor([[1.0, -2.0]] * 4)})
    with torch.no_grad():
        assert (enc(o) - enc(o2)).abs().max() > 1e-3  # the goal changes the features
    agent = SAC(256, 2, SACConfig(hidden=16, actor_update_every=1, shift_pad=0), enc.train())
    for g in agent.critic_opt.param_groups:
        g["lr"] = 0.0
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    agent.update(o, torch.zeros(4, 2), torch.rand(4), torch.ones(4), o2, gen=torch.Generator().manual_seed(0))
    assert all(torch.equal(before[k], v) for k, v in enc.state_dict().items()), "the actor loss reached GoT"


def test_rgb_noise_only_in_training_and_the_gray_transform_is_luminance():
    torch.manual_seed(0)
    enc = encoders.build("got", {RGB: 3, DEPTH: 1}, (128, 160), gray=[RGB])
    o = _obs({RGB: 3, DEPTH: 1})
    with torch.no_grad():
        enc.eval()
        assert torch.equal(enc(o), enc(o))
        enc.train()
        assert not torch.equal(enc(o), enc(o))  # sigma = 0.05 noise on the appearance stream
        g = enc.eval()._appearance(o)
    lum = 0.299 * o[RGB][:, 0] + 0.587 * o[RGB][:, 1] + 0.114 * o[RGB][:, 2]
    assert torch.allclose(g[:, 0], lum, atol=1e-6)


def test_export_then_load_through_the_eval_observation_path_gives_the_same_features(tmp_path):
    """What the exported GoT computes on env observations through `mmds eval`'s pipe (depth clipped at
    5 m, scaled to [0, 1], invalid 0; RGB / 255; the goal) equals the module on the same inputs."""
    from mmds.finetune.observe import ObservationPipe, resolve, to_inputs

    env = mmds.make_env("nav:pointgoal", modalities=("rgb", "depth", "state"), seed=0)
    obs, _ = env.reset(seed=0)
    torch.manual_seed(0)
    enc = encoders.build("got", {RGB: 3, DEPTH: 1}, (128, 160), fusion="late", gray=[RGB])
    norm = {RGB: {"kind": "rgb", "scale": 1 / 255}, DEPTH: {"kind": "depth", "clip": 5.0}}
    encoders.export(enc, tmp_path / "enc", frame_stack=1, normalisation=norm, method="test")
    src = resolve(str(tmp_path / "enc"), (), (), 0, 1, 1.0, 0)
    assert src.hw == (128, 160) and src.modalities == ("rgb", "depth")
    src.with_goal()
    assert src.encoder is not None and getattr(src.encoder, "uses_goal", False)  # read, not appended
    pipe = ObservationPipe(src)
    pipe.reset(obs)
    with torch.no_grad():
        got = src.encoder(to_inputs({k: v[None] for k, v in pipe.current().items()}, "cpu"))
        d = np.clip(np.nan_to_num(obs["images.head_depth"]), 0, 5.0) / 5.0
        direct = enc.eval()({RGB: torch.from_numpy(obs["images.head"]).permute(2, 0, 1)[None].float() / 255,
                             DEPTH: torch.from_numpy(d)[None, None].float(),
                             GOAL: torch.from_numpy(obs["goal"])[None]})
    assert torch.allclose(got, direct, atol=2e-3)  # depth frames are float16 in the pipe
    assert (got - direct).abs().max() < 1e-1 * direct.abs().max()


def test_a_conv_encoder_on_nav_gets_the_goal_appended():
    from mmds.finetune.observe import GoalConcat, resolve

    src = resolve("scratch", (), ("head",), (128, 160), 1, 5.0, 0).with_goal()
    assert isinstance(src.encoder, GoalConcat) and src.encoder.feature_dim == 2 * 50 + 2  # rgb, depth trunks + goal
    o = _obs({RGB: 3, DEPTH: 1})
    with torch.no_grad():
        h = src.encoder(o)
    assert torch.allclose(h[:, -2:], o[GOAL] * torch.tensor([0.1, 1 / np.pi]))


def test_got_sac_and_discrete_ppo_on_nav_end_to_end(tmp_path):
    """`mmds eval --env nav:pointgoal --encoder got` from the CLI with a held-out-layout condition, then
    `mmds report` with success / SPL / collisions, then `mmds collect --policy` with the trained agent;
    PPO with discrete actions and collision counting (A2C's protocol) in-process."""
    run = tmp_path / "got"
    cmd = [sys.executable, "-m", "mmds", "eval", "--env", "nav:pointgoal", "--encoder", "got", "--frames", "24",
           "--seeds", "1", "--eval-every", "12", "--eval-episodes", "1", "--eval-conditions", "normal,layouts=test",
           "--env-option", "max_steps=8", "--env-option", "arena=8x6", "--fusion", "parallel", "--size", "80x64",
           "--encoder-option", "width=32", "--out", str(run)]
    for k, v in TINY.items():
        cmd += ["--option", f"{k}={v}"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["config"]["size"] == [64, 80] and cfg["agent"]["discount"] == 0.999  # GoT-SAC's Table 1
    assert cfg["agent"]["replay_size"] == 20000 and cfg["agent"]["grad_clip"] == 1.0
    rows = [json.loads(x) for x in (run / "seed_0" / "metrics.jsonl").read_text().splitlines()]
    assert {r["condition"] for r in rows} == {"normal", "layouts=test"}
    assert all({"success_rate", "spl_mean", "collisions_mean", "path_length_mean"} <= set(r) for r in rows)
    train = [json.loads(x) for x in (run / "seed_0" / "train.jsonl").read_text().splitlines()]
    assert "success" in train[0] and "collisions" in train[0]
    enc_cfg = json.loads((run / "seed_0" / "policy" / "encoder" / "encoder.json").read_text())
    assert enc_cfg["arch"] == "got" and enc_cfg["kwargs"]["fusion"] == "parallel" and enc_cfg["kwargs"]["width"] == 32
    assert enc_cfg["normalisation"][DEPTH]["clip"] == 5.0

    ppo = tmp_path / "ppo"
    evaluate(EvalConfig(env="nav:pointgoal", encoder="state", algo="ppo", frames=32, seeds=1, eval_every=16,
                        eval_episodes=1, out=str(ppo), env_options={"actions": "discrete", "collision": "count",
                                                                    "max_steps": 8},
                        options={"num_envs": 2, "rollout_steps": 8, "minibatch_size": 8, "hidden": 16,
                                 "epochs": 1}))
    prow = [json.loads(x) for x in (ppo / "seed_0" / "metrics.jsonl").read_text().splitlines()][-1]
    assert "success_rate" in prow

    rep = subprocess.run([sys.executable, "-m", "mmds", "report", str(run), str(ppo), "--out", str(tmp_path / "rep")],
                         capture_output=True, text=True, timeout=300)
    assert rep.returncode == 0, rep.stderr[-2000:]
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "success mean ± std" in md and "SPL IQM [95% CI]" in md and "collisions" in md
    assert (tmp_path / "rep" / "curves_success_rate.png").is_file()

    from mmds.record import CollectConfig, collect

    for policy, opts in ((run / "seed_0" / "policy", {"max_steps": 8, "arena": "8x6"}),
                         (ppo / "seed_0" / "policy", {"actions": "discrete", "collision": "count"})):
        out = tmp_path / f"ds_{policy.parent.parent.name}"
        collect(CollectConfig(out=str(out), env="nav:pointgoal", episodes=1, max_steps=4, size=(64, 80),
                              modalities=("rgb", "depth", "state"), policy=str(policy), env_options=opts))
        info = json.loads((out / "meta" / "info.json").read_text())
        assert "observation.goal" in info["features"]


def test_pretraining_methods_train_got_on_a_nav_dataset(tmp_path):
    from mmds.pretrain import PretrainConfig, pretrain
    from mmds.record import CollectConfig, collect

    data = tmp_path / "nav"
    collect(CollectConfig(out=str(data), env="nav:pointgoal", episodes=3, max_steps=12, size=(64, 80),
                          modalities=("rgb", "depth", "state"), policy="expert", noise=0.2,
                          env_options={"arena": "8x6", "min_goal_distance": 3.0}))
    s = pretrain(PretrainConfig(method="curl", data=str(data), encoder="got", batch_size=8, steps=20,
                                frame_stack=1, out=str(tmp_path / "curl"), tensorboard=False, log_every=10))
    cfg = json.loads((tmp_path / "curl" / "encoder" / "encoder.json").read_text())
    assert cfg["arch"] == "got" and cfg["normalisation"][DEPTH]["clip"] == 5.0
    assert s["feature_spread"]["relative"] > 0.1, s["feature_spread"]
    from mmds.errors import MmdsError

    with pytest.raises(MmdsError, match="does not apply to ddm"):
        pretrain(PretrainConfig(method="ddm", data=str(data), encoder="got", steps=1, out=str(tmp_path / "x")))


@pytest.mark.parametrize("kwargs,match", [({"blocks": 5000}, "blocks must be"), ({"width": 4096}, "width must be"),
                                          ({"fusion": "sideways"}, "does not describe"), ({"heads": 0}, "heads must")])
def test_a_hostile_got_encoder_json_is_refused_before_anything_is_built(tmp_path, kwargs, match):
    from mmds.errors import MmdsRuntimeError

    enc = encoders.build("got", {RGB: 3, DEPTH: 1}, (64, 80), width=32)
    path = encoders.export(enc, tmp_path / "e", frame_stack=1)
    cfg = json.loads((path / "encoder.json").read_text())
    cfg["kwargs"].update(kwargs)
    (path / "encoder.json").write_text(json.dumps(cfg))
    with pytest.raises(MmdsRuntimeError, match=match):
        encoders.load(path)


def test_an_exported_got_drives_frozen_ppo_with_discrete_actions(tmp_path):
    torch.manual_seed(0)
    enc = encoders.build("got", {RGB: 3, DEPTH: 1}, (64, 80), width=32)
    norm = {RGB: {"kind": "rgb", "scale": 1 / 255}, DEPTH: {"kind": "depth", "clip": 5.0}}
    path = encoders.export(enc, tmp_path / "enc", frame_stack=1, normalisation=norm, method="test")
    evaluate(EvalConfig(env="nav:pointgoal", encoder=str(path), mode="frozen", algo="ppo", frames=16, seeds=1,
                        eval_every=8, eval_episodes=1, out=str(tmp_path / "run"),
                        env_options={"actions": "discrete", "max_steps": 6},
                        options={"num_envs": 2, "rollout_steps": 4, "minibatch_size": 8, "hidden": 16, "epochs": 1}))
    rows = [json.loads(x) for x in (tmp_path / "run" / "seed_0" / "metrics.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in rows] == [0, 8, 16] and "spl_mean" in rows[-1]
    after = encoders.load(tmp_path / "run" / "seed_0" / "policy" / "encoder").state_dict()
    assert all(torch.equal(enc.state_dict()[k], v) for k, v in after.items())  # frozen: untouched


def test_nav_defaults_are_the_papers():
    from mmds.finetune.config import agent_config, resolved

    cfg = resolved(EvalConfig(env="nav:pointgoal", encoder="got"))
    assert cfg.size == (128, 160) and cfg.cameras == ("head",) and cfg.frame_stack == 1
    assert cfg.eval_episodes == 50 and cfg.eval_every == 15_000  # §3.6: 50 greedy rollouts, ~ every 50 episodes
    a = agent_config(cfg)
    assert (a.lr, a.discount, a.replay_size, a.critic_tau, a.grad_clip) == (1e-3, 0.999, 20_000, 0.005, 1.0)
    assert a.target_update_every == 1 and a.shift_pad == 0  # Table 1; the augmentation is GoT's RGB noise
    dmc = resolved(EvalConfig(env="dmc:cartpole-swingup"))
    assert dmc.size == 84 and dmc.eval_every == 10_000 and dmc.frame_stack == 3 and agent_config(dmc).discount == 0.99
