"""The simulated LiDAR against independent references: mj_ray per beam, a wall at a known distance,
a box, CARLA-style timing with motion distortion, noise and dropout; and its BEV images."""

import mujoco
import numpy as np
import pytest

from mmds.errors import MmdsError
from mmds.sensors.bev import BevConfig, bev_image
from mmds.sensors.lidar import PRESETS, Lidar, LidarConfig, beam_directions, lidar_config

SCENE = """
<mujoco>
  <option timestep="0.01"/>
  <worldbody>
    <geom name="floor" type="plane" size="20 20 0.1" rgba="0.5 0.5 0.5 1"/>
    <geom name="wall" type="box" pos="5.1 0 1" size="0.1 10 1" rgba="1 1 1 1"/>
    <geom name="box" type="box" pos="0 -3 0.5" size="0.5 0.5 0.5" rgba="1 0 0 1"/>
    <body name="robot" pos="0 0 1">
      <joint name="slide" type="slide" axis="1 0 0"/>
      <geom name="chassis" type="sphere" size="0.2" mass="1"/>
      <site name="lidar" pos="0 0 0"/>
    </body>
  </worldbody>
</mujoco>
"""


def _scene():
    model = mujoco.MjModel.from_xml_string(SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "lidar")


def _lidar(model, site, **kw):
    cfg = LidarConfig(**({"channels": 8, "elevation": (-20.0, 10.0), "points_per_revolution": 90, "range_m": 30.0,
                          "rotation_hz": 10.0, "distortion": False} | kw))
    return Lidar(model, site, cfg, fps=10.0, substeps=10)


def test_every_beam_equals_mj_ray():
    model, data, site = _scene()
    lidar = _lidar(model, site)
    dirs = beam_directions(lidar.cfg).reshape(-1, 3)
    body = int(model.site_bodyid[site])
    want = []
    for d in dirs:  # the independent reference: one mj_ray per beam
        gid = np.array([-1], np.int32)
        r = mujoco.mj_ray(model, data, data.site_xpos[site], d.copy(), None, 1, body, gid)
        if gid[0] >= 0 and 0 <= r <= 30.0:
            want.append(d * r)
    scan = lidar.scan(data)
    assert scan.cast == 8 * 90 and scan.points.dtype == np.float32 and scan.points.shape[1] == 4
    np.testing.assert_allclose(scan.points[:, :3], np.array(want), atol=1e-5)
    assert 0 < len(want) < len(dirs)  # upward beams over the wall's top see nothing within range
    assert (scan.points[:, 3] >= 0).all() and (scan.points[:, 3] <= 1).all()


def test_a_wall_at_a_known_distance_and_a_box():
    model, data, site = _scene()
    lidar = _lidar(model, site, channels=1, elevation=(0.0, 0.0), points_per_revolution=360)
    pts = lidar.scan(data).points
    ahead = pts[np.argmin(np.abs(np.arctan2(pts[:, 1], pts[:, 0])))]  # azimuth 0: straight at the wall
    np.testing.assert_allclose(ahead[:3], [5.0, 0.0, 0.0], atol=1e-6)
    assert ahead[3] == pytest.approx(1.0, abs=1e-6)  # white wall, normal incidence
    az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
    wall = np.abs(az) < 40  # x = 5 over +-40 degrees: r = 5 / cos(az)
    np.testing.assert_allclose(pts[wall, 0], 5.0, atol=1e-5)
    # the box (x in [-0.5, 0.5], y in [-3.5, -2.5], z in [0, 1]) at the sensor's height z = 1: its top edge,
    # so the level ray grazes it; one 5 degrees down reaches its face at y = -2.5
    down = Lidar(model, site, LidarConfig(channels=1, elevation=(-5.0, -5.0), points_per_revolution=360,
                                          distortion=False), fps=10.0, substeps=1).scan(data).points
    face = down[np.abs(np.degrees(np.arctan2(down[:, 1], down[:, 0])) + 90) < 5]
    np.testing.assert_allclose(face[:, 1], -2.5, atol=1e-5)
    red = 0.299  # the red box's luma
    assert face[np.argmin(np.abs(face[:, 0])), 3] == pytest.approx(red * np.cos(np.radians(5)), abs=1e-4)


def test_bev_cells_of_the_wall_scan():
    model, data, site = _scene()
    pts = _lidar(model, site, channels=1, elevation=(0.0, 0.0), points_per_revolution=360).scan(data).points
    cfg = BevConfig(extent=(-8.0, 8.0, -8.0, 8.0), cell=0.5, channels=("occupancy", "max_height", "density"),
                    z_range=(-2.0, 2.0)).check()
    img = bev_image(pts, cfg)
    assert img.shape == (3, 32, 32) and img.dtype == np.float32
    row, col = int((8.0 - 5.0) // 0.5), int((8.0 - 0.0) // 0.5)  # x = 5 ahead, y = 0: row 6, column 16
    assert img[0, row, col] == 1.0 and img[1, row, col] == pytest.approx(0.5)  # z = 0 in [-2, 2]
    assert img[0, row - 1].sum() == 0 and img[0, :row].sum() == 0  # nothing beyond the wall
    n = int(np.sum((np.floor((8.0 - pts[:, 0]) / 0.5) == row) & (np.floor((8.0 - pts[:, 1]) / 0.5) == col)))
    assert n >= 1 and img[2, row, col] == pytest.approx(min(1.0, np.log1p(n) / np.log(64)))


def test_bev_channels_by_hand():
    pts = np.array([[1.2, 0.3, 0.5, 0.9], [1.4, 0.1, -0.5, 0.2], [3.9, -3.9, 0.0, 0.4], [9.0, 0.0, 0.0, 1.0],
                    [1.0, 0.0, 5.0, 1.0]], np.float32)  # the last two: outside the extent, above z_range
    cfg = BevConfig(extent=(0.0, 4.0, -4.0, 4.0), cell=1.0, channels=("density", "intensity", "max_height",
                                                                       "occupancy"), z_range=(-1.0, 1.0)).check()
    img = bev_image(pts, cfg)
    assert img.shape == (4, 4, 8)
    # points 0 and 1: x in [1, 2) -> row 2, y in (0, 1] -> column 3
    assert img[0, 2, 3] == pytest.approx(np.log(3) / np.log(64)) and img[3, 2, 3] == 1.0
    assert img[2, 2, 3] == pytest.approx(0.75) and img[1, 2, 3] == pytest.approx(0.9)  # the highest point's
    assert img[3, 0, 7] == 1.0 and img[3].sum() == 2.0  # point 2: x 3.9 -> row 0, y -3.9 -> column 7
    assert bev_image(np.zeros((0, 4)), cfg).sum() == 0


def test_timing_follows_carla_and_shows_motion_distortion():
    model, data, site = _scene()
    cfg = LidarConfig(channels=1, elevation=(0.0, 0.0), points_per_revolution=360, range_m=30.0, rotation_hz=5.0)
    lidar = Lidar(model, site, cfg, fps=10.0, substeps=4)  # half a revolution a frame
    assert lidar.azimuths_per_frame == 180
    seen = []
    for _ in range(2):
        for k in range(4):
            data.qpos[0] += 0.25  # the platform drives forward 1 m over the frame
            mujoco.mj_forward(model, data)
            lidar.substep(data, k)
        seen.append(lidar.scan(data))
    assert [s.cast for s in seen] == [180, 180]  # the two frames' sectors tile one revolution
    # each quarter of a frame's sector is cast after its substep, from where the platform was then
    for frame, (lo, x_at) in enumerate(((0, (4.75, 4.5)), (-45, (3.0,)))):
        pts = seen[frame].points
        az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
        for i, x in enumerate(x_at):
            part = pts[(az >= lo + 45 * i + 0.5) & (az < lo + 45 * (i + 1) - 0.5)]
            assert len(part) > 15  # the wall (y within +-10 m) ends near 66 degrees at x = 4.5
            np.testing.assert_allclose(part[:, 0], x, atol=1e-5)
    model2, data2, site2 = _scene()
    data2.qpos[0] = 1.0
    mujoco.mj_forward(model2, data2)
    instant = Lidar(model2, site2, LidarConfig(**{**cfg.__dict__, "distortion": False}), fps=10.0, substeps=4)
    p = instant.scan(data2).points
    assert p[np.abs(p[:, 1]) < 1e-6][0, 0] == pytest.approx(4.0, abs=1e-5)  # every beam at the frame instant


def test_noise_and_dropout():
    model, data, site = _scene()
    clean = _lidar(model, site, channels=1, elevation=(0.0, 0.0), points_per_revolution=2000).scan(data)
    noisy = Lidar(model, site, LidarConfig(channels=1, elevation=(0.0, 0.0), points_per_revolution=2000,
                                           range_noise=0.05, dropout=0.5, distortion=False), fps=10.0, substeps=1,
                  seed=1).scan(data)
    assert abs(len(noisy.points) / len(clean.points) - 0.5) < 0.05
    r_clean = np.linalg.norm(clean.points[:, :3], axis=1)
    az_c = np.round(np.degrees(np.arctan2(clean.points[:, 1], clean.points[:, 0])), 3)
    az_n = np.round(np.degrees(np.arctan2(noisy.points[:, 1], noisy.points[:, 0])), 3)
    ref = dict(zip(az_c, r_clean, strict=True))
    err = np.linalg.norm(noisy.points[:, :3], axis=1) - np.array([ref[a] for a in az_n])
    assert abs(err.std() - 0.05) < 0.01 and abs(err.mean()) < 0.01


def test_presets_and_bad_options():
    assert PRESETS["carla-64"].rays_per_revolution == 64 * 195 and PRESETS["carla-64"].rotation_hz == 20.0
    assert lidar_config("vlp16", range_m=50.0).range_m == 50.0
    with pytest.raises(MmdsError, match="unknown lidar preset 'hdl'"):
        lidar_config("hdl")
    for kw, msg in (({"channels": 0}, "channels"), ({"range_m": float("inf")}, "range_m"),
                    ({"dropout": 1.0}, "dropout"), ({"elevation": (10.0, -10.0)}, "elevation"),
                    ({"points_per_revolution": 0}, "points_per_revolution"), ({"rotation_hz": 0.0}, "rotation_hz"),
                    ({"range_noise": -0.1}, "range_noise")):
        with pytest.raises(MmdsError, match=msg):
            LidarConfig(**kw).check()
    with pytest.raises(MmdsError, match="at most 4096"):
        BevConfig(extent=(-100.0, 100.0, -100.0, 100.0), cell=0.01).check()
    with pytest.raises(MmdsError, match="channels must be distinct names"):
        BevConfig(channels=("occupancy", "colour")).check()
    with pytest.raises(MmdsError, match="extent must be x_min < x_max"):
        BevConfig(extent=(1.0, -1.0, -1.0, 1.0)).check()
