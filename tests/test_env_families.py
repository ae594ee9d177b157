"""The env family registry: a toy family registered in this file runs through `mmds eval` and `mmds report`;
unknown prefixes, the built-in families and their defaults in EvalConfig resolution."""

import json
import subprocess
import sys

import numpy as np
import pytest
from dm_control import suite

import mmds
from mmds.envs import check_env_id, family_of, registered_families
from mmds.envs.dmc import DMCMultiModalEnv
from mmds.envs.families import FamilyDefaults, Metric, register_family, unregister_family
from mmds.envs.task import SuiteTask, refuse_layouts
from mmds.errors import MmdsError

TOY_TASKS = ("balance",)


class ToyTask(SuiteTask):
    """cartpole-balance cut to 1 s (13 agent steps at action repeat 8), with an ``upright`` metric:
    the pole's cosine at the episode's last step."""

    def __init__(self, env_id: str):
        super().__init__("dmc:cartpole-balance")
        self.name = env_id.split(":", 1)[1]

    def load(self, condition, seed: int):
        refuse_layouts(condition)
        env = suite.load("cartpole", "balance", task_kwargs={"random": seed, "time_limit": 1.0})
        self.physics = env.physics
        return env

    def reset_info(self) -> dict:
        return {"upright": float(self.physics.pole_angle_cosine()[0])}

    def end_step(self, terminated: bool, truncated: bool, info: dict) -> tuple[bool, bool]:
        info.update(self.reset_info())
        return terminated, truncated


def check_toy(env_id: str, env_options: dict) -> None:
    if env_id.split(":", 1)[1] not in TOY_TASKS:
        raise MmdsError(f"unknown task {env_id!r}: toy tasks are toy:balance")
    if env_options:
        raise MmdsError("toy tasks take no task options")


TOY_DEFAULTS = FamilyDefaults(size=16, eval_every=200, eval_episodes=2,
                              sac={"seed_steps": 20, "batch_size": 16, "hidden": 32})


@pytest.fixture
def toy():
    @register_family("toy", check=check_toy, defaults=TOY_DEFAULTS, usage="toy:balance",
                     metrics=(Metric("upright", label="upright", curve=True),))
    def make_toy(env_id: str, **kwargs):
        check_toy(env_id, kwargs.pop("env_options", None) or {})
        return DMCMultiModalEnv(env_id, task=ToyTask(env_id), **kwargs)

    yield family_of("toy:balance")
    unregister_family("toy")


def test_a_toy_family_runs_through_eval_and_report(toy, tmp_path):
    from mmds.finetune import EvalConfig, evaluate
    from mmds.finetune.report import report

    env = mmds.make_env("toy:balance", modalities="state", seed=0)
    _, info = env.reset(seed=0)
    assert env.describe()["task"] == "balance" and "upright" in info
    summary = evaluate(EvalConfig(encoder="state", env="toy:balance", frames=400, seeds=1, out=str(tmp_path / "run")))
    rows = [json.loads(x) for x in (tmp_path / "run" / "seed_0" / "metrics.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in rows] == [0, 200, 400]  # the family's eval_every
    assert all(r["episodes"] == 2 and 0.0 <= r["upright_mean"] <= 1.0 and "upright_std" in r for r in rows)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["agent"]["seed_steps"] == 20 and config["agent"]["hidden"] == 32  # the family's SAC defaults
    r = report([tmp_path / "run"], tmp_path / "report", reps=50)
    assert r["rows"][0]["upright_mean_mean"] == pytest.approx(rows[-1]["upright_mean"])
    md = (tmp_path / "report" / "report.md").read_text()
    assert "| upright mean ± std | upright IQM [95% CI] |" in md.splitlines()[0]
    assert any(f.endswith("curves_upright_mean.png") for f in r["figures"])
    assert summary["final_return"]["normal"][0] == rows[-1]["return_mean"]


def test_unknown_prefix_is_one_line_naming_the_families():
    for call in (lambda: family_of("gym:CartPole-v1"), lambda: mmds.make_env("gym:CartPole-v1"),
                 lambda: check_env_id("gym:CartPole-v1")):
        with pytest.raises(MmdsError) as err:
            call()
        msg = str(err.value)
        assert "unknown task 'gym:CartPole-v1'" in msg and "dmc:, nav:" in msg and "\n" not in msg


def test_registry_lists_dmc_and_nav_with_their_metrics():
    fams = registered_families()
    assert {"dmc", "nav"} <= set(fams)
    nav, dmc = fams["nav"], fams["dmc"]
    assert nav.columns == {"success_rate": "success", "spl_mean": "SPL", "collisions_mean": "collisions"}
    assert nav.metric_keys == ("success", "spl", "collisions", "path_length") and nav.layouts
    assert nav.curves == ("success_rate", "spl_mean")
    assert dmc.metrics == () and not dmc.layouts and dmc.defaults.hw == (84, 84) and nav.defaults.hw == (128, 160)
    from mmds.encoders.got import GOT_DEPTH_CLIP

    assert nav.defaults.depth_clip == GOT_DEPTH_CLIP and dmc.defaults.depth_clip is None


def test_importing_the_registry_loads_no_torch_mujoco_or_dm_control():
    code = ("import sys, mmds.envs.families as f; f.family_of('nav:pointgoal'); "
            "print(sorted(m for m in ('torch', 'mujoco', 'dm_control') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_family_defaults_resolve_eval_configs(toy):
    from mmds.finetune.config import EvalConfig, agent_config, check, resolved

    nav = resolved(EvalConfig(env="nav:pointgoal"))
    assert (nav.size, nav.cameras, nav.eval_every, nav.eval_episodes) == ((128, 160), ("head",), 15_000, 50)
    dmc = resolved(EvalConfig(env="dmc:cartpole-swingup"))
    assert (dmc.size, dmc.cameras, dmc.eval_every, dmc.eval_episodes) == (84, (), 10_000, 10)
    t = resolved(EvalConfig(env="toy:balance", size=(20, 24), eval_episodes=3))
    assert (t.size, t.eval_every, t.eval_episodes) == ((20, 24), 200, 3)  # given values win over defaults
    assert agent_config(EvalConfig(env="nav:pointgoal")).discount == 0.999  # GoT-SAC, the family's
    assert agent_config(EvalConfig(env="dmc:cheetah-run")).lr == 2e-4  # DrQ's per-domain setting
    assert agent_config(EvalConfig(env="toy:balance", options={"hidden": 8})).hidden == 8
    with pytest.raises(MmdsError, match="layouts= applies to nav: tasks only"):
        check(EvalConfig(env="toy:balance", encoder="state", condition="layouts=test"))
    with pytest.raises(MmdsError, match="toy tasks are toy:balance"):
        check(EvalConfig(env="toy:hop", encoder="state"))


def test_episode_metrics_follow_the_family():
    from mmds.finetune.seed_run import episode_metrics

    infos = [{"success": True, "spl": 0.5, "collisions": 1, "path_length": 4.0},
             {"success": False, "spl": 0.0, "collisions": 3, "path_length": 6.0}]
    m = episode_metrics(infos, family_of("nav:pointgoal").metrics)
    assert list(m) == ["success_rate", "success_std", "spl_mean", "spl_std", "collisions_mean", "collisions_std",
                       "path_length_mean", "path_length_std"]
    assert m["success_rate"] == 0.5 and m["collisions_mean"] == 2.0 and m["path_length_std"] == 1.0
    assert episode_metrics(infos) == m  # every registered family's metrics (PPO's call)
    assert episode_metrics([{"discount": 1.0}], family_of("dmc:cartpole-swingup").metrics) == {}
    assert np.isfinite(list(m.values())).all()
