"""One-pass rendering: depth against ray casts, RGB against dm_control's own render, segmentation ids."""

import mujoco
import numpy as np
import pytest
from dm_control import suite

import mmds
from mmds.envs.cameras import pixel_ray
from mmds.envs.renderer import OnePassRenderer, profile_render_flags


def _stepped_physics(seed=0, steps=30):
    env = suite.load("cartpole", "swingup", task_kwargs={"random": seed})
    env.reset()
    for _ in range(steps):
        env.step(np.array([0.7]))
    return env.physics


@pytest.mark.parametrize("profile", ["fast", "standard"])
def test_one_pass_equals_separate_renders(profile):
    physics = _stepped_physics()
    r = OnePassRenderer(physics, [0, 1], 84, 84, profile)
    for cam in (0, 1):
        frame = r.render(cam, rgb=True, depth=True, segmentation=True)
        rgb = physics.render(84, 84, camera_id=cam, render_flag_overrides=profile_render_flags(profile) or None)
        depth = physics.render(84, 84, camera_id=cam, depth=True)
        seg = physics.render(84, 84, camera_id=cam, segmentation=True)
        assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (84, 84, 3)
        np.testing.assert_array_equal(frame.rgb, rgb)
        np.testing.assert_array_equal(frame.depth, depth)
        is_geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        np.testing.assert_array_equal(frame.segmentation, np.where(is_geom, seg[..., 0], -1))


def test_segmentation_ids_are_model_geoms():
    env = mmds.make_env("dmc:cartpole-swingup", modalities="segmentation", size=84, seed=0)
    obs, _ = env.reset(seed=0)
    seg = obs["segmentation.fixed"]
    ids = set(np.unique(seg).tolist())
    model = env.physics.model
    names = {model.id2name(i, "geom") for i in ids if i >= 0}
    assert -1 in ids  # the sky is background
    assert {"floor", "cart", "pole_1"} <= names
    assert all(-1 <= i < model.ngeom for i in ids)


@pytest.mark.parametrize("size", [84, 128])
def test_depth_matches_ray_cast_within_1cm(size):
    env = mmds.make_env("dmc:cartpole-swingup", modalities="depth", size=size, seed=3)
    obs, _ = env.reset(seed=3)
    for _ in range(3):
        obs, *_ = env.step(np.array([0.5], np.float32))
    depth = obs["images.fixed_depth"]
    cam = env.cameras[0]
    T = env.camera_extrinsics("fixed")
    physics = env.physics
    geomgroup = np.ones(6, np.uint8)
    geomid = np.zeros(1, np.int32)
    checked = 0
    rows = [size // 2] + list(np.linspace(size * 0.55, size - 2, 6).astype(int))  # centre, then the floor
    for row in rows:
        for col in (size // 2, size // 3, (2 * size) // 3):
            origin, direction = pixel_ray(cam, T, row, col)
            dist = mujoco.mj_ray(physics.model.ptr, physics.data.ptr, origin, direction, geomgroup, 1, -1, geomid)
            if dist < 0:
                continue
            z = dist * float(direction @ T[:3, 2])  # distance along the optical axis
            assert abs(depth[row, col] - z) < 0.01, (row, col, depth[row, col], z)
            checked += 1
    assert checked >= 10


def test_centre_pixel_depth_on_the_pole_or_cart_matches_ray():
    """The image centre of lookatcart always sees the cart: checks the pixel convention at the centre."""
    env = mmds.make_env("dmc:cartpole-swingup", modalities="depth", cameras=["lookatcart"], size=85, seed=0)
    obs, _ = env.reset(seed=0)
    T = env.camera_extrinsics("lookatcart")
    origin, direction = pixel_ray(env.cameras[0], T, 42, 42)
    np.testing.assert_allclose(direction, T[:3, 2], atol=1e-12)  # the centre pixel looks along the axis
    dist = mujoco.mj_ray(env.physics.model.ptr, env.physics.data.ptr, origin, direction,
                         np.ones(6, np.uint8), 1, -1, np.zeros(1, np.int32))
    assert dist > 0
    assert abs(obs["images.lookatcart_depth"][42, 42] - dist) < 0.01


def test_intrinsics_project_geom_centre_onto_its_segmentation():
    env = mmds.make_env("dmc:cartpole-swingup", modalities="segmentation", size=84, seed=0)
    obs, _ = env.reset(seed=0)
    physics = env.physics
    cart = physics.model.name2id("cart", "geom")
    T = env.camera_extrinsics("fixed")
    p_cam = np.linalg.inv(T) @ np.append(physics.data.geom_xpos[cart], 1.0)
    assert p_cam[2] > 0  # in front of the camera
    u, v, w = env.cameras[0].K @ p_cam[:3]
    row, col = int(round(v / w)), int(round(u / w))
    assert obs["segmentation.fixed"][row, col] == cart


def test_fast_profile_disables_multisampling_and_shadows():
    env = mmds.make_env("dmc:cartpole-swingup", modalities="rgb", size=84, profile="fast")
    flags = env.renderer._scene.flags  # the renderer (and its GL context) is made on first use
    assert env.physics.model.vis.quality.offsamples == 0
    assert not flags[mujoco.mjtRndFlag.mjRND_SHADOW] and not flags[mujoco.mjtRndFlag.mjRND_REFLECTION]
    std = mmds.make_env("dmc:cartpole-swingup", modalities="rgb", size=84, profile="standard")
    assert std.renderer.profile == "standard"
    assert std.physics.model.vis.quality.offsamples == 4
    a, _ = env.reset(seed=0)
    b, _ = std.reset(seed=0)
    assert not np.array_equal(a["images.fixed"], b["images.fixed"])  # the profiles do look different

