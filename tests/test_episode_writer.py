"""The fast LeRobot episode writer writes what LeRobotDataset's own API writes; MCAP templates are exact."""

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mmds.datasets.episode_writer import FastEpisodeDataset, video_stats
from mmds.datasets.features import to_frame
from mmds.datasets.lerobot_io import EpisodeDataset, open_dataset
from mmds.datasets.mcap_writer import EpisodeMcapWriter, joint_layout, typestore
from mmds.record import CollectConfig
from mmds.record.recorder import dataset_features, make_env

N = 24


@pytest.fixture(scope="module")
def episode():
    cfg = CollectConfig(modalities=("rgb", "depth", "segmentation", "state"), size=32)
    env = make_env(cfg)
    feats = dataset_features(cfg, env)
    obs, info = env.reset(seed=5)
    rng = np.random.default_rng(5)
    frames, steps = [], []
    for t in range(N):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        nobs, r, _te, _tr, ninfo = env.step(a)
        f = to_frame(obs, a, r, t == N - 1, feats, "cartpole-swingup")
        f["t_ns"] = np.array([info["t_ns"]], np.int64)
        frames.append(f)
        steps.append((obs, info, a, r))
        obs, info = nobs, ninfo
    return env, feats, frames, steps


@pytest.fixture(scope="module")
def both(episode, tmp_path_factory):
    env, feats, frames, _ = episode
    roots = {}
    for name, cls in (("lerobot", EpisodeDataset), ("fast", FastEpisodeDataset)):
        root = tmp_path_factory.mktemp(name) / "ds"
        w = cls(root, env.fps, feats, "h264", env.depth_max, N)
        for f in frames:
            w.add(dict(f))
        w.close()
        roots[name] = root
    return roots["lerobot"], roots["fast"]


def _hf_info(table):
    meta = json.loads(table.schema.metadata[b"huggingface"])
    meta.pop("fingerprint", None)  # a random id that the `datasets` library adds
    return meta


def test_data_info_and_videos_equal_lerobots_own_writer(both):
    ref, fast = both
    a = pq.read_table(ref / "data/chunk-000/file-000.parquet")
    b = pq.read_table(fast / "data/chunk-000/file-000.parquet")
    assert a.schema.remove_metadata() == b.schema.remove_metadata()
    assert _hf_info(a) == _hf_info(b)
    assert a.equals(b)
    assert json.loads((ref / "meta/info.json").read_text()) == json.loads((fast / "meta/info.json").read_text())
    assert pq.read_table(ref / "meta/tasks.parquet").equals(pq.read_table(fast / "meta/tasks.parquet"))
    for key, fmt in (("observation.images.fixed", "rgb24"), ("observation.images.fixed_depth", "gray12le")):
        va = _decode(ref / f"videos/{key}/chunk-000/file-000.mp4", fmt)
        vb = _decode(fast / f"videos/{key}/chunk-000/file-000.mp4", fmt)
        assert va.shape == vb.shape and len(va) == N, key
        if fmt == "gray12le":  # lossless: the same 12-bit codes
            np.testing.assert_array_equal(va, vb)
        else:  # same encoder settings and pixels; x264 output is usually bit-identical, not always
            assert np.abs(va.astype(int) - vb.astype(int)).mean() < 1.0, key


def _decode(path, fmt: str) -> np.ndarray:
    import av

    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format=fmt) for f in c.decode(c.streams.video[0])])


def test_episode_metadata_and_stats_match(both):
    ref, fast = both
    ea = pq.read_table(ref / "meta/episodes/chunk-000/file-000.parquet").to_pylist()[0]
    eb = pq.read_table(fast / "meta/episodes/chunk-000/file-000.parquet").to_pylist()[0]
    assert ea.keys() == eb.keys()
    for k in ea:
        if not k.startswith("stats/"):
            assert ea[k] == eb[k], k
        elif "observation.images" in k:
            # lerobot's streaming encoder estimates quantiles with histograms; ours are exact
            np.testing.assert_allclose(np.array(ea[k], float), np.array(eb[k], float), rtol=0.02, atol=0.01,
                                       err_msg=k)
        else:
            np.testing.assert_allclose(np.array(ea[k], float), np.array(eb[k], float), rtol=1e-6, err_msg=k)


def test_fast_dataset_reads_back_with_plain_lerobot(both, episode):
    _, fast = both
    env, _, frames, steps = episode
    ds = open_dataset(fast)
    assert len(ds) == N and ds.meta.total_episodes == 1
    for i in (0, N // 2, N - 1):
        item = ds[i]
        obs = steps[i][0]
        depth = item["observation.images.fixed_depth"].numpy()[0]
        inside = obs["images.fixed_depth"] < env.depth_max
        assert np.abs(depth - obs["images.fixed_depth"])[inside].max() < 0.002
        rgb = (item["observation.images.fixed"].numpy().transpose(1, 2, 0) * 255).round()
        assert np.abs(rgb - obs["images.fixed"].astype(float)).mean() < 6  # lossy H.264 at crf 30
        np.testing.assert_array_equal(item["observation.state"].numpy(), frames[i]["observation.state"])
        np.testing.assert_array_equal(item["observation.segmentation.fixed"].numpy(),
                                      frames[i]["observation.segmentation.fixed"])
        assert int(item["t_ns"]) == int(frames[i]["t_ns"][0])


def test_video_stats_are_exact():
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, (9, 7, 3), dtype=np.uint8) for _ in range(5)]
    s = video_stats(frames, depth=False)
    x = np.stack(frames).reshape(-1, 3).astype(float)
    assert s["count"].tolist() == [5 * 9 * 7] and s["mean"].shape == (3, 1, 1)
    np.testing.assert_allclose(s["mean"].ravel() * 255, x.mean(0))
    np.testing.assert_allclose(s["std"].ravel() * 255, x.std(0))
    np.testing.assert_allclose(s["min"].ravel() * 255, x.min(0))
    for q in (1, 10, 50, 90, 99):
        np.testing.assert_allclose(s[f"q{q:02d}"].ravel() * 255, np.quantile(x, q / 100, axis=0), err_msg=str(q))
    d = [rng.random((4, 4, 1), dtype=np.float32) * 3 for _ in range(3)]
    sd = video_stats(d, depth=True)  # metres, not divided by 255
    np.testing.assert_allclose(sd["q50"].ravel(), np.quantile(np.stack(d).astype(float), 0.5))


def test_fast_writer_abort_and_refusals(episode, tmp_path):
    env, feats, frames, _ = episode
    w = FastEpisodeDataset(tmp_path / "a", env.fps, feats, "h264", env.depth_max)
    w.add(dict(frames[0]))
    w.abort()  # closes the encoders; the caller deletes the folder
    with pytest.raises(ValueError, match="at least one frame"):
        FastEpisodeDataset(tmp_path / "b", env.fps, feats, "h264", env.depth_max).close()
    img = dict(feats, **{"observation.images.fixed": dict(feats["observation.images.fixed"], dtype="image")})
    with pytest.raises(ValueError, match="video and array features"):
        FastEpisodeDataset(tmp_path / "c", env.fps, img, "h264", env.depth_max)


def test_mcap_templates_give_rosbags_bytes(episode, tmp_path):
    """Patched messages deserialise to the frame's values and re-serialise to the same bytes."""
    env, _, _, steps = episode
    w = EpisodeMcapWriter(tmp_path / "e.mcap", env.cameras, *joint_layout(env.physics), {"k": 1})
    sent = []
    w._write_raw = lambda topic, typename, data, t_ns: sent.append((topic, typename, bytes(data), t_ns))
    for obs, info, a, r in steps[:4]:
        w.write_frame(obs, {}, a, r, info["t_ns"], {})
    ts = typestore()
    by_topic: dict[str, list] = {}
    for topic, typename, data, t_ns in sent:
        msg = ts.deserialize_cdr(data, typename)
        assert bytes(ts.serialize_cdr(msg, typename)) == data, topic
        by_topic.setdefault(topic, []).append((msg, t_ns))
    assert len(by_topic["/fixed/color/image_raw"]) == 4
    for k, (obs, info, a, r) in enumerate(steps[:4]):
        img, t_ns = by_topic["/fixed/color/image_raw"][k]
        assert t_ns == info["t_ns"] and img.header.stamp.sec * 10**9 + img.header.stamp.nanosec == t_ns
        np.testing.assert_array_equal(img.data.reshape(obs["images.fixed"].shape), obs["images.fixed"])
        depth, _ = by_topic["/fixed/aligned_depth_to_color/image_raw"][k]
        np.testing.assert_array_equal(depth.data.view(np.float32).reshape(32, 32), obs["images.fixed_depth"])
        info_msg, _ = by_topic["/fixed/color/camera_info"][k]
        assert info_msg.header.stamp.nanosec == t_ns % 10**9 and info_msg.k[0] > 0
        np.testing.assert_array_equal(by_topic["/mmds/state"][k][0].data, obs["state"])
        np.testing.assert_array_equal(by_topic["/mmds/physics"][k][0].data, obs["physics"])
        np.testing.assert_array_equal(by_topic["/mmds/action"][k][0].data, np.asarray(a, np.float32).ravel())
        assert by_topic["/mmds/reward"][k][0].data == pytest.approx(r, rel=1e-6)
    w.abort()
    assert not Path(tmp_path / "e.mcap").exists()
