"""The multi-modal environment: keys, shapes, spaces, cameras, seeds, action repeat and argument errors."""

import numpy as np
import pytest
from dm_control.mujoco.engine import Camera

import mmds
from mmds.errors import MmdsError
from mmds.sensors import voxel_grid
from mmds_testutil import run_steps

ALL = "rgb,depth,segmentation,events,state"


def test_observation_keys_shapes_and_dtypes():
    env = mmds.make_env("dmc:cartpole-swingup", modalities=ALL, cameras=["fixed", 1], size=84, seed=0)
    obs, info = env.reset(seed=0)
    expect = {
        "images.fixed": ((84, 84, 3), np.uint8), "images.fixed_depth": ((84, 84), np.float32),
        "segmentation.fixed": ((84, 84), np.int32), "events.fixed": ((5, 84, 84), np.float32),
        "images.lookatcart": ((84, 84, 3), np.uint8), "images.lookatcart_depth": ((84, 84), np.float32),
        "segmentation.lookatcart": ((84, 84), np.int32), "events.lookatcart": ((5, 84, 84), np.float32),
        "state": ((5,), np.float32), "physics": ((4,), np.float64),
    }
    assert {k: (v.shape, v.dtype) for k, v in obs.items()} == expect
    assert env.observation_space.contains(obs)
    assert info["events"]["fixed"].size == 0 and info["t_ns"] == 0  # nothing before the first frame
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert info["t_ns"] == 80_000_000  # action repeat 8 x 10 ms
    assert isinstance(reward, float) and not terminated and not truncated
    state = next(s for s in env.spec_streams if s.key == "state")
    assert state.names == ["position[0]", "position[1]", "position[2]", "velocity[0]", "velocity[1]"]
    assert {s.feature_key for s in env.spec_streams} == {f"observation.{k}" for k in expect}


def test_voxel_observation_is_built_from_the_raw_events():
    env = mmds.make_env("dmc:cartpole-swingup", modalities="events", size=48, seed=1)
    run = run_steps(env, 3, seed=1, action=1.0)
    (_, prev), (obs, info) = run[-2], run[-1]
    ev = info["events"]["fixed"]
    assert ev.size > 0 and ev["t_ns"].min() >= prev["t_ns"] and ev["t_ns"].max() <= info["t_ns"]
    np.testing.assert_allclose(obs["events.fixed"], voxel_grid(ev, 5, 48, 48, prev["t_ns"], info["t_ns"]))
    frame_env = mmds.make_env("dmc:cartpole-swingup", modalities="events", size=48, seed=1, event_repr="frame")
    fobs, finfo = run_steps(frame_env, 3, seed=1, action=1.0)[-1]
    assert fobs["events.fixed"].shape == (2, 48, 48) and fobs["events.fixed"].sum() == finfo["events"]["fixed"].size
    raw_env = mmds.make_env("dmc:cartpole-swingup", modalities="events", size=48, seed=1, event_repr="raw")
    robs, rinfo = run_steps(raw_env, 3, seed=1, action=1.0)[-1]
    assert "events.fixed" not in robs
    np.testing.assert_array_equal(rinfo["events"]["fixed"], ev)


def test_subframe_renders_refine_event_timing():
    kw = dict(modalities="events", size=48, seed=2)
    coarse = run_steps(mmds.make_env("dmc:cartpole-swingup", **kw), 4, seed=2, action=1.0)
    fine = run_steps(mmds.make_env("dmc:cartpole-swingup", event_subframes=True, **kw), 4, seed=2, action=1.0)
    n_coarse = sum(len(np.unique(i["events"]["fixed"]["t_ns"])) for _, i in coarse)
    n_fine = sum(len(np.unique(i["events"]["fixed"]["t_ns"])) for _, i in fine)
    assert n_fine > n_coarse  # intermediate renders give crossing times inside the action repeat
    np.testing.assert_array_equal(coarse[-1][0]["physics"], fine[-1][0]["physics"])


def test_identical_seeds_give_identical_streams():
    kw = dict(modalities=ALL, size=48, condition="noisy+occlusion", events="noisy")
    a = run_steps(mmds.make_env("dmc:cartpole-swingup", seed=3, **kw), 4, seed=3)
    b = run_steps(mmds.make_env("dmc:cartpole-swingup", seed=3, **kw), 4, seed=3)
    c = run_steps(mmds.make_env("dmc:cartpole-swingup", seed=4, **kw), 4, seed=4)
    for (oa, ia), (ob, ib) in zip(a, b, strict=True):
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
        np.testing.assert_array_equal(ia["events"]["fixed"], ib["events"]["fixed"])
        assert ia.get("occlusion") == ib.get("occlusion")
    assert not np.array_equal(a[-1][0]["images.fixed"], c[-1][0]["images.fixed"])


def test_reset_with_seed_replays_the_episode():
    env = mmds.make_env("dmc:cartpole-swingup", modalities="rgb,state", size=48, condition="noisy")
    first = run_steps(env, 3, seed=11)
    again = run_steps(env, 3, seed=11)
    for (oa, _), (ob, _) in zip(first, again, strict=True):
        np.testing.assert_array_equal(oa["images.fixed"], ob["images.fixed"])
        np.testing.assert_array_equal(oa["state"], ob["state"])


@pytest.mark.parametrize(("env_id", "repeat"), [("dmc:cartpole-swingup", 8), ("dmc:cheetah-run", 4),
                                                ("dmc:walker-walk", 2), ("dmc:reacher-easy", 4),
                                                ("dmc:cup-catch", 4), ("dmc:acrobot-swingup", 2)])
def test_any_suite_task_runs_with_literature_action_repeat(env_id, repeat):
    env = mmds.make_env(env_id, modalities="rgb,depth,state", size=64, seed=0)
    assert env.action_repeat == repeat
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(env.action_space.sample())
    assert obs[f"images.{env.cameras[0].name}"].shape == (64, 64, 3)
    assert np.isfinite(obs["state"]).all()
    assert env.fps == pytest.approx(1.0 / (env._dmc.control_timestep() * repeat))


@pytest.mark.parametrize("env_id", ["dmc:cartpole-swingup", "dmc:walker-walk", "dmc:cup-catch", "nav:pointgoal"])
def test_substeps_without_observation_give_the_same_episodes(env_id, monkeypatch):
    """An action repeat's intermediate substeps skip dm_control's observation (mmds.envs.substep): whole
    episodes (every observation, reward, end, and the physics state) equal stepping through dm_control's step."""
    from dm_control.rl import control

    import mmds.envs.dmc as dmc

    def episodes(fast: bool) -> list:
        if not fast:
            monkeypatch.setattr(dmc, "step_without_observation", lambda env, a: control.Environment.step(env, a))
        env = mmds.make_env(env_id, modalities="rgb,state", size=16, seed=3)
        rng, out = np.random.default_rng(0), []
        for ep in range(2):
            env.reset(seed=ep)
            done, n = False, 0
            while not done and n < 130:  # cartpole reaches its time limit (125 steps)
                obs, r, term, trunc, _ = env.step(rng.uniform(env.action_space.low, env.action_space.high))
                out.append((obs, r, term, trunc, env._dmc.physics.get_state().copy()))
                done, n = term or trunc, n + 1
        monkeypatch.undo()
        return out

    fast, plain = episodes(True), episodes(False)
    assert len(fast) == len(plain)
    for (of, rf, tf, uf, pf), (op, rp, tp, up, pp) in zip(fast, plain, strict=True):
        assert (rf, tf, uf) == (rp, tp, up)
        np.testing.assert_array_equal(pf, pp)
        for k in op:
            np.testing.assert_array_equal(of[k], op[k])


def test_size_128_and_rectangular():
    env = mmds.make_env("dmc:cartpole-swingup", modalities="rgb,depth", size=128)
    assert env.reset()[0]["images.fixed"].shape == (128, 128, 3)
    env = mmds.make_env("dmc:cartpole-swingup", modalities="rgb", size=(60, 80))
    assert env.reset()[0]["images.fixed"].shape == (60, 80, 3)
    assert env.cameras[0].K[0, 2] == pytest.approx(39.5)


def test_intrinsics_and_extrinsics_agree_with_dm_control_camera_matrix():
    env = mmds.make_env("dmc:cartpole-swingup", modalities="rgb", cameras=["lookatcart"], size=84)
    env.reset(seed=0)
    env.step(np.ones(1, np.float32))
    physics = env.physics
    P_dm = Camera(physics, 84, 84, camera_id=1).matrix
    T = env.camera_extrinsics("lookatcart")
    P_ours = env.cameras[0].K @ np.linalg.inv(T)[:3]
    for point in ([0.0, 0.0, 1.0], [0.3, -0.2, 0.5], physics.named.data.geom_xpos["cart"]):
        x = np.append(point, 1.0)
        a, b = P_dm @ x, P_ours @ x
        np.testing.assert_allclose(a[:2] / a[2], b[:2] / b[2], atol=1e-6)  # the same pixel
    desc = env.describe()
    assert desc["cameras"][0]["fovy_deg"] == 45.0 and len(desc["cameras"][0]["K"]) == 3


@pytest.mark.parametrize(("kwargs", "message"), [
    (dict(env_id="dmc:cartpole-swimup"), "unknown task 'dmc:cartpole-swimup': choose one of dmc:cartpole-balance"),
    (dict(env_id="cartpole"), "use 'dmc:<domain>-<task>'"),
    (dict(cameras=["top"]), "unknown camera 'top': choose one of fixed, lookatcart"),
    (dict(cameras=[7]), "unknown camera 7"),
    (dict(modalities="rgb,lidar"), "unknown modality 'lidar': choose one of rgb, depth"),
    (dict(size=0), "image size must be a positive integer"),
    (dict(size=-84), "image size must be a positive integer"),
    (dict(condition="foggy"), "unknown condition 'foggy'"),
    (dict(profile="pretty"), "unknown visual profile 'pretty'"),
    (dict(event_repr="histogram"), "unknown event representation 'histogram'"),
    (dict(events="dvs"), "unknown event preset 'dvs'"),
    (dict(cameras=["fixed", 0]), "listed twice"),
])
def test_bad_arguments_give_one_line_errors(kwargs, message):
    kwargs = {"env_id": "dmc:cartpole-swingup", **kwargs}
    with pytest.raises(MmdsError) as err:
        mmds.make_env(kwargs.pop("env_id"), **kwargs)
    assert message in str(err.value)
    assert "\n" not in str(err.value)
