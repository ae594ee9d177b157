"""Each condition changes what it should and nothing else; occlusion masks one stream at the set ratio."""

import numpy as np
import pytest

import mmds
from mmds.envs.conditions import Lighting, get_condition
from mmds.errors import MmdsError
from mmds_testutil import run_steps

MODS = "rgb,depth,segmentation,events,state"
STEPS = 6


def rollout(condition: str, **kw):
    env = mmds.make_env("dmc:cartpole-swingup", modalities=MODS, size=64, condition=condition, seed=5, **kw)
    return run_steps(env, STEPS, seed=5)


@pytest.fixture(scope="module")
def normal():
    return rollout("normal")


def same_geometry(a, b):
    for (oa, _), (ob, _) in zip(a, b, strict=True):
        for key in ("segmentation.fixed", "state", "physics"):
            np.testing.assert_array_equal(oa[key], ob[key])


def event_count(run):
    return sum(len(info["events"]["fixed"]) for _, info in run)


def test_normal_rgb_is_the_plain_render(normal):
    env = mmds.make_env("dmc:cartpole-swingup", modalities="rgb", size=64, seed=5)
    obs, _ = env.reset(seed=5)
    np.testing.assert_array_equal(obs["images.fixed"], env.renderer.render(0, depth=False).rgb)
    np.testing.assert_array_equal(obs["images.fixed"], normal[0][0]["images.fixed"])


def test_midnight_darkens_rgb_keeps_depth_and_event_contrast(normal):
    night = rollout("midnight")
    same_geometry(normal, night)
    for (on, _), (om, _) in zip(normal, night, strict=True):
        np.testing.assert_array_equal(on["images.fixed_depth"], om["images.fixed_depth"])
        assert om["images.fixed"].mean() < 0.25 * on["images.fixed"].mean()
        assert om["images.fixed"].std() < 0.25 * on["images.fixed"].std()
    # Events are computed before exposure clipping and quantisation: most of the contrast survives.
    assert event_count(night) > 0.5 * event_count(normal) > 0


def test_dazzling_overexposes_rgb_only(normal):
    dazz = rollout("dazzling")
    same_geometry(normal, dazz)
    for (on, _), (od, _) in zip(normal, dazz, strict=True):
        np.testing.assert_array_equal(on["images.fixed_depth"], od["images.fixed_depth"])
        assert (od["images.fixed"] == 255).mean() > 0.3 > (on["images.fixed"] == 255).mean()
    assert event_count(dazz) > 0.5 * event_count(normal)


def test_noisy_adds_sensor_noise_without_changing_the_scene(normal):
    noisy = rollout("noisy")
    same_geometry(normal, noisy)
    for (on, _), (oz, _) in zip(normal, noisy, strict=True):
        diff = oz["images.fixed"].astype(float) - on["images.fixed"]
        assert diff.std() > 3 and abs(diff.mean()) < 2  # zero-mean noise, same exposure
        dn, dz = on["images.fixed_depth"], oz["images.fixed_depth"]
        surface = dn < 4.0  # inside the working range (depth_max is 8.5 m here)
        err = dz[surface] - dn[surface]
        assert 0 < np.abs(err).mean() < 0.1 and abs(np.median(err)) < 0.01
    assert event_count(noisy) > 1.5 * event_count(normal)  # background activity


def test_occlusion_masks_one_stream_at_the_set_ratio(normal):
    occ = rollout("occlusion")
    same_geometry(normal, occ)
    image_keys = ["images.fixed", "images.fixed_depth", "events.fixed"]
    hit = set()
    for (on, _), (oo, info) in zip(normal, occ, strict=True):
        stream, (y0, x0, h, w) = info["occlusion"]["stream"], info["occlusion"]["rect"]
        hit.add(stream)
        assert abs(h * w / (64 * 64) - 0.2) < 0.02
        for key in image_keys:
            # events are (B, H, W): put the image axes first so one indexing serves every stream
            a, b = (np.moveaxis(o[key], 0, -1) if key.startswith("events") else o[key] for o in (oo, on))
            if key == stream:
                assert not a[y0:y0 + h, x0:x0 + w].any()
                outside = np.ones(a.shape[:2], bool)
                outside[y0:y0 + h, x0:x0 + w] = False
                np.testing.assert_array_equal(a[outside], b[outside])
            else:
                np.testing.assert_array_equal(a, b)
        ev = info["events"]["fixed"]
        if stream == "events.fixed":
            assert not ((ev["y"] >= y0) & (ev["y"] < y0 + h) & (ev["x"] >= x0) & (ev["x"] < x0 + w)).any()
    assert len(hit) >= 2  # the stream is drawn at random


def test_occlusion_ratio_option():
    env = mmds.make_env("dmc:cartpole-swingup", modalities="rgb", size=84, condition="occlusion", occlusion=0.4)
    _, info = env.reset(seed=0)
    _, _, h, w = info["occlusion"]["rect"]
    assert abs(h * w / 84**2 - 0.4) < 0.02


def test_conditions_compose_and_bad_names_are_clear():
    c = get_condition("midnight+occlusion")
    assert c.lighting.illuminance < 1 and c.occlusion == 0.2 and c.name == "midnight+occlusion"
    with pytest.raises(MmdsError, match="unknown condition 'foggy'"):
        get_condition("foggy")
    with pytest.raises(MmdsError, match=r"occlusion ratio must be in \[0, 1\)"):
        get_condition("occlusion", occlusion=1.5)


def _render_with_lights_scaled(k: float):
    from dm_control import suite

    from mmds.envs.renderer import OnePassRenderer

    env = suite.load("cartpole", "swingup", task_kwargs={"random": 0})
    env.reset()
    Lighting(ambient=k, diffuse=k, specular=k).apply_to_model(env.physics.model)
    frame = OnePassRenderer(env.physics, [0], 84, 84, "fast").render(0, segmentation=True)
    return frame.rgb.astype(float), frame.segmentation


def test_shading_is_linear_in_light_intensity():
    """Why illuminance is applied in float: halving every MuJoCo light halves lit radiance (to 1 DN).

    Untextured geoms (cart, pole); textured ones (the floor) deviate by a few DN where OpenGL
    clamps the summed lighting at 1 before multiplying by the texture.
    """
    full, seg = _render_with_lights_scaled(1.0)
    half, _ = _render_with_lights_scaled(0.5)
    lit = (seg > 0)[..., None] & (full < 250)
    assert lit.sum() > 300
    assert np.abs(half - 0.5 * full)[lit].max() <= 1.0


def test_conditions_change_the_model_lights():
    night = mmds.make_env("dmc:cartpole-swingup", modalities="rgb", condition="midnight")
    m = night.physics.model
    assert np.all(m.light_ambient == 0) and np.all(m.vis.headlight.ambient == 0)
    assert np.allclose(m.light_diffuse, 0.7)  # diffuse untouched
    dazz = mmds.make_env("dmc:cartpole-swingup", modalities="rgb", condition="dazzling")
    assert np.allclose(dazz.physics.model.light_specular, 0.3 * 6.0)
