"""Event simulator: moving edges, static scenes, thresholds, sigma, refractory period, noise, representations."""

import numpy as np
import pytest

from mmds.errors import MmdsError
from mmds.sensors import EventConfig, EventSimulator, event_config, event_frame, voxel_grid
from mmds.sensors.events import EVENT_DTYPE

H, W = 4, 20
EPS = 1e-3
L_DARK, DELTA_L = np.log(0.05 + EPS), 1.0
V_PX_S, RAMP_PX = 10.0, 2.0  # edge speed (px/s) and width of its log-intensity ramp (px)
DT_NS = 50_000_000  # samples every 50 ms: ramp knots fall on sample times, so interpolation is exact


def edge_image(t_s: float, direction: int = +1) -> np.ndarray:
    """Linear intensity of a ramp edge moving right: pixel x rises by DELTA_L in log between x/v and (x+w)/v."""
    x = np.arange(W, dtype=np.float64)
    frac = np.clip((V_PX_S * t_s - x) / RAMP_PX, 0.0, 1.0)
    if direction < 0:
        frac = 1.0 - frac
    L = L_DARK + frac * DELTA_L
    return np.broadcast_to(np.exp(L) - EPS, (H, W)).copy()


def simulate(cfg: EventConfig, direction=+1, seconds=2.6, seed=0) -> np.ndarray:
    sim = EventSimulator(H, W, cfg, seed=seed)
    sim.reset(edge_image(0.0, direction), 0)
    parts = [sim.step(edge_image(k * DT_NS * 1e-9, direction), k * DT_NS) for k in range(1, int(seconds / 0.05) + 1)]
    return np.concatenate(parts)


def test_moving_edge_polarity_count_and_timing():
    cfg = EventConfig(pos_threshold=0.3, neg_threshold=0.3)
    ev = simulate(cfg)
    assert ev.dtype == EVENT_DTYPE
    assert np.all(ev["p"] == 1)  # brightening edge: ON events only
    assert len(ev) == H * W * 3  # floor(1.0 / 0.3) crossings per pixel
    assert np.all(np.diff(ev["t_ns"]) >= 0)  # sorted by time
    for x in (0, 7, 19):
        t = np.sort(ev["t_ns"][(ev["x"] == x) & (ev["y"] == 1)])
        expected = np.array([x / V_PX_S + k * 0.3 / DELTA_L * RAMP_PX / V_PX_S for k in (1, 2, 3)]) * 1e9
        np.testing.assert_allclose(t, expected, atol=1_000)  # within 1 microsecond
    off = simulate(cfg, direction=-1)
    assert np.all(off["p"] == -1) and len(off) == H * W * 3


def test_static_scene_gives_no_events_without_noise():
    sim = EventSimulator(H, W, "ddm", seed=0)
    img = edge_image(0.7)
    sim.reset(img, 0)
    assert sum(len(sim.step(img, k * DT_NS)) for k in range(1, 30)) == 0


def test_thresholds_are_honoured_per_polarity():
    cfg = EventConfig(pos_threshold=0.3, neg_threshold=0.15)
    assert len(simulate(cfg, +1)) == H * W * 3  # floor(1 / 0.3)
    assert len(simulate(cfg, -1)) == H * W * 6  # floor(1 / 0.15)


def test_sigma_draws_per_pixel_thresholds():
    sim = EventSimulator(100, 100, EventConfig(pos_threshold=0.3, neg_threshold=0.3, sigma=0.05), seed=1)
    assert abs(sim.pos_thr.std() - 0.05) < 0.005 and abs(sim.pos_thr.mean() - 0.3) < 0.005
    assert not np.array_equal(sim.pos_thr, sim.neg_thr)
    cfg = EventConfig(pos_threshold=0.3, neg_threshold=0.3, sigma=0.05)
    ev = simulate(cfg, seed=4)
    thr = EventSimulator(H, W, cfg, seed=4).pos_thr
    counts = np.zeros((H, W), int)
    np.add.at(counts, (ev["y"], ev["x"]), 1)
    np.testing.assert_array_equal(counts, np.floor(DELTA_L / thr).astype(int))


def test_refractory_period_is_honoured():
    cfg = EventConfig(pos_threshold=0.3, neg_threshold=0.3, refractory_ns=100_000_000)  # 100 ms > 60 ms spacing
    ev = simulate(cfg)
    for x in range(W):
        t = np.sort(ev["t_ns"][(ev["x"] == x) & (ev["y"] == 0)])
        assert len(t) == 2  # crossings at +60 and +180 ms pass; the one at +120 ms is suppressed
        assert np.all(np.diff(t) >= cfg.refractory_ns)


def test_shot_noise_rate_and_hot_pixels():
    cfg = EventConfig(shot_noise_hz=5.0, hot_pixel_fraction=0.01, hot_pixel_hz=100.0)
    sim = EventSimulator(50, 50, cfg, seed=2)
    img = np.full((50, 50), 0.5)
    sim.reset(img, 0)
    ev = np.concatenate([sim.step(img, k * DT_NS) for k in range(1, 21)])  # 1 s
    hot = np.isin(ev["y"].astype(int) * 50 + ev["x"], sim.hot_pixels)
    n_shot = (~hot).sum()
    assert abs(n_shot - 5.0 * 2500) < 5 * np.sqrt(5.0 * 2500)
    assert abs(hot.sum() - 25 * 100) < 5 * np.sqrt(2500)
    assert set(np.unique(ev["p"][~hot])) == {-1, 1}


def test_leak_gives_on_events_in_a_static_scene():
    sim = EventSimulator(10, 10, EventConfig(pos_threshold=0.2, neg_threshold=0.2, leak_rate_hz=2.0), seed=0)
    img = np.full((10, 10), 0.3)
    sim.reset(img, 0)
    ev = np.concatenate([sim.step(img, k * DT_NS) for k in range(1, 41)])  # 2 s at 2 thresholds/s
    assert np.all(ev["p"] == 1)
    assert len(ev) == 100 * 4


def test_identical_seeds_give_identical_streams():
    cfg = EventConfig(pos_threshold=0.2, neg_threshold=0.2, sigma=0.05, shot_noise_hz=3.0,
                      hot_pixel_fraction=0.05, hot_pixel_hz=20.0)
    a, b, c = simulate(cfg, seed=7), simulate(cfg, seed=7), simulate(cfg, seed=8)
    np.testing.assert_array_equal(a, b)
    assert len(a) != len(c) or not np.array_equal(a, c)


def test_voxel_grid_sums_equal_polarity_sums(rng):
    n, B, h, w = 5000, 5, 12, 16
    ev = np.zeros(n, EVENT_DTYPE)
    ev["x"], ev["y"] = rng.integers(0, w, n), rng.integers(0, h, n)
    ev["t_ns"] = np.sort(rng.integers(1000, 2000, n))
    ev["p"] = rng.choice([-1, 1], n)
    grid = voxel_grid(ev, B, h, w, 1000, 2000)
    assert grid.shape == (B, h, w) and grid.dtype == np.float32
    psum = np.zeros((h, w))
    np.add.at(psum, (ev["y"], ev["x"]), ev["p"])
    np.testing.assert_allclose(grid.sum(axis=0), psum, atol=1e-4)
    # bilinear in time: an event at the interval's middle splits between bins around t* = 2
    one = np.zeros(1, EVENT_DTYPE)
    one["t_ns"], one["p"] = 1375, 1  # t* = 4 * 0.375 = 1.5
    g = voxel_grid(one, B, h, w, 1000, 2000)
    np.testing.assert_allclose(g[:, 0, 0], [0, 0.5, 0.5, 0, 0])
    frame = event_frame(ev, h, w)
    np.testing.assert_array_equal(frame[0] - frame[1], psum)
    assert frame.sum() == n


def test_bad_event_parameters_are_clear():
    with pytest.raises(MmdsError, match="unknown event preset 'nope'"):
        event_config("nope")
    with pytest.raises(MmdsError, match="pos_threshold must be > 0"):
        event_config("ideal", pos_threshold=0.0)
    with pytest.raises(MmdsError, match="events: unknown option 'treshold' for the event simulator"):
        event_config({"treshold": 0.2})
