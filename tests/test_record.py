"""mmds collect: LeRobot and MCAP round trips, workers, resume after kill -9, inspection, errors."""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mmds import fsio
from mmds.datasets import layout
from mmds.datasets.features import unflatten
from mmds.datasets.lerobot_io import open_dataset
from mmds.datasets.mcap_writer import typestore
from mmds.datasets.sidecar import read_events, sidecar_path
from mmds.datasets.validate import repair, validate
from mmds.envs import make_env
from mmds.errors import MmdsError
from mmds.policies import make_policy
from mmds.record import CollectConfig, collect

MODS = ("rgb", "depth", "segmentation", "events", "state")
BASE = dict(modalities=MODS, size=32, episodes=2, max_steps=6, seed=3)


def replay(cfg: CollectConfig, index: int):
    """Re-run episode ``index`` exactly as the collector does: [(obs, info, action, reward)]."""
    env = make_env(cfg.env, modalities=cfg.modalities, cameras=cfg.cameras, size=cfg.size,
                   condition=cfg.condition, seed=cfg.seed, events=cfg.events)
    policy = make_policy(cfg.policy, env.action_space, cfg.noise)
    obs, info = env.reset(seed=cfg.seed + index)
    policy.reset(cfg.seed + index)
    out = []
    for _ in range(cfg.max_steps):
        a = policy.act(obs)
        nobs, r, te, tr, ninfo = env.step(a)
        out.append((obs, info, a, r))
        obs, info = nobs, ninfo
        if te or tr:
            break
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    cfg = CollectConfig(out=str(tmp_path_factory.mktemp("c") / "ds"), format=("lerobot", "mcap"), **BASE)
    summary = collect(cfg)
    return cfg, Path(cfg.out), summary


def test_summary_and_layout(dataset):
    cfg, root, summary = dataset
    assert summary["episodes"] == 2 and summary["frames"] == 12 and summary["bytes"] > 0
    assert (root / "meta" / "info.json").is_file() and (root / "meta" / "mmds.json").is_file()
    assert sorted(p.name for p in (root / "mcap").iterdir()) == ["episode-000000.mcap", "episode-000001.mcap"]
    assert not layout.finished_staged(root) and not list(root.rglob("*.partial")) and not list(root.rglob("*.tmp"))
    meta = json.loads((root / "meta" / "mmds.json").read_text())
    assert meta["config"]["seed"] == 3 and meta["versions"]["lerobot"] == "0.6.1" and meta["command"]
    assert meta["spec"]["cameras"][0]["K"][0][0] > 0 and meta["spec"]["events"]["simulator"]["pos_threshold"] == 0.3
    assert [e["seed"] for e in meta["episodes"]] == [3, 4]


def test_plain_lerobot_reads_it_back(dataset):
    """No mmds import: lerobot alone loads the dataset; depth within 2 mm, everything else exact."""
    cfg, root, _ = dataset
    script = textwrap.dedent(f"""
        import json, numpy as np
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        ds = LeRobotDataset("any/name", root={str(root)!r}, video_backend="pyav", depth_output_unit="m")
        out = {{}}
        for i in range(len(ds)):
            s = ds[i]
            out[i] = {{k: np.asarray(v).tolist() for k, v in s.items() if k != "task"}}
        result = {{"len": len(ds), "episodes": ds.meta.total_episodes, "frames": out}}
        json.dump(result, open({str(root / "dump.json")!r}, "w"))
        import sys; sys.exit(0 if "mmds" not in sys.modules else 3)
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    dump = json.loads((root / "dump.json").read_text())
    (root / "dump.json").unlink()
    assert dump["len"] == 12 and dump["episodes"] == 2
    depth_max = json.loads((root / "meta" / "mmds.json").read_text())["spec"]["depth_encoding"]["depth_max"]
    ds = open_dataset(root)
    seg_ft = ds.meta.features["observation.segmentation.fixed"]
    row = 0
    for ep in range(2):
        for obs, info, action, reward in replay(cfg, ep):
            f = {k: np.asarray(v) for k, v in dump["frames"][str(row)].items()}
            rgb = (f["observation.images.fixed"].transpose(1, 2, 0) * 255).round()
            assert np.abs(rgb - obs["images.fixed"]).mean() < 8  # lossy video: bounded, not exact
            depth, ref = f["observation.images.fixed_depth"][0], obs["images.fixed_depth"]
            inside = ref < depth_max
            assert inside.mean() > 0.3 and np.abs(depth[inside] - ref[inside]).max() <= 0.002
            np.testing.assert_array_equal(unflatten(f["observation.segmentation.fixed"], seg_ft),
                                          obs["segmentation.fixed"])
            np.testing.assert_allclose(f["observation.state"], obs["state"], rtol=0, atol=0)
            np.testing.assert_allclose(f["observation.physics"], obs["physics"], rtol=1e-6)
            np.testing.assert_allclose(f["action"], action, rtol=0, atol=0)
            assert f["next.reward"] == pytest.approx(reward, rel=1e-6)
            assert int(f["t_ns"]) == info["t_ns"] and int(f["episode_index"]) == ep
            row += 1
        assert bool(f["next.done"])  # the last frame of an episode is done


def test_event_sidecar_matches_the_stream(dataset):
    cfg, root, _ = dataset
    steps = replay(cfg, 1)
    ev, fi = read_events(sidecar_path(root, "fixed", 1))
    expected = np.concatenate([info["events"]["fixed"] for _, info, _, _ in steps])
    np.testing.assert_array_equal(ev, expected)
    counts = [len(i["events"]["fixed"]) for _, i, _, _ in steps]
    np.testing.assert_array_equal(fi, np.repeat(np.arange(len(steps)), counts))


def test_rosbags_and_mcap_ros2_read_the_mcap(dataset):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    cfg, root, _ = dataset
    steps = replay(cfg, 0)
    path = root / "mcap" / "episode-000000.mcap"
    seen = {}
    with AnyReader([path], default_typestore=typestore()) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics["/fixed/color/image_raw"] == "sensor_msgs/msg/Image"
        assert topics["/fixed/events"] == "dvs_msgs/msg/EventArray"
        assert {"/fixed/aligned_depth_to_color/image_raw", "/fixed/color/camera_info", "/joint_states", "/tf",
                "/mmds/action", "/mmds/reward", "/mmds/state"} <= set(topics)
        for conn, t, raw in reader.messages():
            k = seen.setdefault(conn.topic, 0)
            seen[conn.topic] += 1
            obs, info, action, reward = steps[k]
            assert t == info["t_ns"]
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/fixed/color/image_raw":
                assert msg.encoding == "rgb8"
                np.testing.assert_array_equal(msg.data.reshape(32, 32, 3), obs["images.fixed"])
            elif conn.topic == "/fixed/aligned_depth_to_color/image_raw":
                assert msg.encoding == "32FC1"
                np.testing.assert_array_equal(msg.data.view(np.float32).reshape(32, 32), obs["images.fixed_depth"])
            elif conn.topic == "/fixed/color/camera_info":
                np.testing.assert_allclose(msg.k.reshape(3, 3), make_env(cfg.env, size=32).cameras[0].K)
            elif conn.topic == "/fixed/events":
                ev = info["events"]["fixed"]
                assert len(msg.events) == len(ev)
                for e, x, y, tn, p in zip(msg.events, ev["x"], ev["y"], ev["t_ns"], ev["p"], strict=True):
                    assert (e.x, e.y, e.ts.sec * 10**9 + e.ts.nanosec, e.polarity) == (x, y, tn, p > 0)
            elif conn.topic == "/mmds/action":
                np.testing.assert_array_equal(msg.data, action)
            elif conn.topic == "/mmds/reward":
                assert msg.data == pytest.approx(reward, rel=1e-6)
            elif conn.topic == "/joint_states":
                assert list(msg.name) == ["slider", "hinge_1"]
                np.testing.assert_allclose(msg.position, obs["physics"][[0, 1]])
    assert seen["/fixed/color/image_raw"] == len(steps) == seen["/tf"]
    with open(path, "rb") as fh:  # mcap's own reader with the ROS 2 decoder (what Foxglove uses)
        decoded = list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert len(decoded) == sum(seen.values())
    images = [m for _, c, _, m in decoded if c.topic == "/fixed/color/image_raw"]
    np.testing.assert_array_equal(np.frombuffer(bytes(images[2].data), np.uint8).reshape(32, 32, 3),
                                  steps[2][0]["images.fixed"])


def test_info_validate_and_view(dataset):
    from mmds.datasets.info import dataset_info
    from mmds.datasets.view import view

    _, root, _ = dataset
    d = dataset_info(root)
    assert d["episodes"] == 2 and d["frames"] == 12 and d["lerobot_fps"] == 12 and d["fps"] == 12.5
    assert {s["key"] for s in d["streams"]} >= {"images.fixed", "images.fixed_depth", "segmentation.fixed"}
    rep = validate(root)
    assert rep.ok, rep.errors
    out = view(root, episode=1, out=root.parent / "views")
    import av

    with av.open(out["video"]) as c:
        assert sum(1 for _ in c.decode(video=0)) == 6
    assert Path(out["contact_sheet"]).read_bytes()[:4] == b"\x89PNG"


def test_view_reads_what_lerobot_dataset_gives_without_torch(dataset):
    """view reads through pyarrow + PyAV (no torch import): the same RGB, metric depth and segmentation as
    LeRobotDataset's items, frame for frame, also for an episode that starts inside a shared video file."""
    from mmds.datasets.features import unflatten
    from mmds.datasets.lerobot_io import open_dataset
    from mmds.datasets.view import episode_frames

    _, root, _ = dataset
    for episode in (0, 1):
        frames, streams, _ = episode_frames(root, episode)
        ds = open_dataset(root, episodes=[episode])
        assert len(frames) == len(ds) == 6
        for i, obs in enumerate(frames):
            item = ds[i]
            for s in streams:
                if s.modality == "rgb":
                    want = (item[s.feature_key].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                    np.testing.assert_array_equal(obs[s.key], want)
                elif s.modality == "depth":
                    np.testing.assert_allclose(obs[s.key], item[s.feature_key].numpy().squeeze(0), rtol=1e-6)
                elif s.modality == "segmentation":
                    np.testing.assert_array_equal(obs[s.key], unflatten(item[s.feature_key].numpy(),
                                                                        ds.meta.features[s.feature_key]))
        assert {s.modality for s in streams} >= {"rgb", "depth", "segmentation"}
    code = ("import sys; from mmds.datasets.view import view; from mmds.datasets.validate import validate; "
            f"view({str(root)!r}, episode=1, out={str(root.parent / 'views-notorch')!r}); "
            f"assert validate({str(root)!r}).ok; print(sorted(m for m in ('torch', 'lerobot') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stderr[-2000:]


def test_torch_free_readers_keep_lerobot_constants():
    from lerobot.datasets import depth_utils

    from mmds.datasets import cache_video, lerobot_read

    assert lerobot_read.DEPTH_QMAX == depth_utils.DEPTH_QMAX
    assert cache_video.LEROBOT_DEPTH_DEFAULTS == {
        "depth_min": depth_utils.DEFAULT_DEPTH_MIN, "depth_max": depth_utils.DEFAULT_DEPTH_MAX,
        "shift": depth_utils.DEFAULT_DEPTH_SHIFT, "use_log": depth_utils.DEFAULT_DEPTH_USE_LOG}
    codes = np.arange(0, 4096, 7, dtype=np.uint16).reshape(1, 1, -1)
    for p in ({"depth_min": 0.0, "depth_max": 8.5, "shift": 0.0, "use_log": False},
              {"depth_min": 0.01, "depth_max": 10.0, "shift": 3.5, "use_log": True}):
        want = depth_utils.dequantize_depth(codes, output_unit="m", output_tensor=False, **p)
        np.testing.assert_allclose(lerobot_read.depth_metres(codes[:, 0], p), want[:, 0], rtol=1e-6)


def test_validate_finds_damage_and_repair_keeps_the_valid_prefix(dataset, tmp_path):
    _, src, _ = dataset
    root = tmp_path / "ds"
    shutil.copytree(src, root)
    mcap = root / "mcap" / "episode-000001.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])  # truncated
    rep = validate(root)
    assert not rep.ok and rep.first_bad_episode == 1
    assert any("episode 1: mcap/episode-000001.mcap is not a complete MCAP file" in e for e in rep.errors)
    result = repair(root)
    assert result["kept_episodes"] == 1 and result["report"]["ok"], result
    assert open_dataset(root).meta.total_episodes == 1 and not mcap.exists()
    (root / "events" / "fixed" / "episode-000000.parquet").unlink()
    assert "event sidecar" in validate(root).errors[0]


def test_workers_give_the_same_dataset_as_one(tmp_path):
    kw = dict(BASE, episodes=3, format=("lerobot", "mcap"))
    # two workers through the CLI, as users run it (the parent never renders, so workers are forked)
    r = _mmds("collect", "--out", str(tmp_path / "two"), "--workers", "2", "--episodes", "3", "--max-steps", "6",
              "--size", "32", "--seed", "3", "--modalities", ",".join(MODS), "--format", "lerobot,mcap")
    assert r.returncode == 0, r.stderr[-2000:]
    one = collect(CollectConfig(out=str(tmp_path / "one"), workers=1, **kw))
    assert one["frames"] == 18 and "18 frames" in r.stdout
    a, b = open_dataset(tmp_path / "one"), open_dataset(tmp_path / "two")
    for col in a.hf_dataset.column_names:
        np.testing.assert_array_equal(np.stack(a.hf_dataset[col]), np.stack(b.hf_dataset[col]), err_msg=col)
    for i in (0, 7, 17):
        for k, v in a[i].items():
            if hasattr(v, "numpy"):
                np.testing.assert_array_equal(v.numpy(), b[i][k].numpy(), err_msg=k)
    for rel in ("mcap/episode-000002.mcap", "events/fixed/episode-000001.parquet"):
        assert (tmp_path / "one" / rel).read_bytes() == (tmp_path / "two" / rel).read_bytes()


def _mmds(*args, **kw):
    return subprocess.run([sys.executable, "-m", "mmds", *args], capture_output=True, text=True, timeout=600, **kw)


def test_kill_9_then_validate_and_resume(tmp_path):
    root = tmp_path / "ds"
    args = ["collect", "--out", str(root), "--episodes", "12", "--max-steps", "25", "--size", "32",
            "--modalities", "rgb,depth,state", "--format", "lerobot,mcap", "--seed", "5"]
    proc = subprocess.Popen([sys.executable, "-m", "mmds", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 240
    while time.time() < deadline and len(layout.finished_staged(root)) < 2:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    staged = layout.finished_staged(root)
    assert 2 <= len(staged) < 12
    # nothing reads as complete: no committed dataset yet, and validate says so
    rep = validate(root)
    assert not rep.ok and "no meta/mmds.json" in rep.errors[0]
    # every finished episode is a dataset lerobot reads; every MCAP file that exists is whole
    for path in staged.values():
        assert open_dataset(path / "lerobot").meta.total_episodes == 1
    for mcap in root.rglob("*.mcap"):
        assert not mcap.name.endswith(".tmp")
        with open(mcap, "rb") as fh:
            from mcap.reader import make_reader

            assert make_reader(fh).get_summary().statistics.message_count > 0
    r = _mmds(*args, "--resume")
    assert r.returncode == 0, r.stderr[-2000:]
    assert validate(root).ok and open_dataset(root).meta.total_episodes == 12
    ref = collect(CollectConfig(out=str(tmp_path / "ref"), episodes=12, max_steps=25, size=32,
                                modalities=("rgb", "depth", "state"), format=("lerobot", "mcap"), seed=5))
    assert ref["frames"] == 300
    a, b = open_dataset(root), open_dataset(tmp_path / "ref")
    for col in ("observation.state", "action", "next.reward", "t_ns", "episode_index"):
        np.testing.assert_array_equal(np.stack(a.hf_dataset[col]), np.stack(b.hf_dataset[col]), err_msg=col)
    assert (root / "mcap/episode-000011.mcap").read_bytes() == (tmp_path / "ref/mcap/episode-000011.mcap").read_bytes()


def test_interrupted_swap_rolls_forward(dataset, tmp_path):
    """A crash in the middle of swapping a merged dataset into place is finished by the next command."""
    _, src, _ = dataset
    root = tmp_path / "ds"
    shutil.copytree(src, root)
    new = layout.state_dir(root) / "merge.tmp"
    shutil.copytree(src, new, ignore=shutil.ignore_patterns(".mmds", "mcap", "events"))
    fsio.write_json_atomic(layout.state_dir(root) / "swap.json", {"new": str(new)})
    old = layout.state_dir(root) / "old"
    old.mkdir()
    os.replace(root / "meta", old / "meta")  # crashed right after taking the old meta out
    os.replace(root / "data", old / "data")
    rep = validate(root)
    assert not rep.ok and "interrupted commit" in rep.errors[0]
    layout.clean_interrupted(root)
    assert validate(root).ok and open_dataset(root).meta.total_episodes == 2
    assert not new.exists() and not old.exists()


def test_config_file_and_cli_overrides(tmp_path):
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("episodes: 1\nmax-steps: 3\nsize: 24\nmodalities: rgb,state\nformat: [mcap]\nseed: 9\n")
    r = _mmds("collect", "--config", str(cfg_file), "--out", str(tmp_path / "y"), "--seed", "4")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "collected 1 new episodes" in r.stdout
    meta = json.loads((tmp_path / "y" / "meta" / "mmds.json").read_text())
    assert meta["config"]["max_steps"] == 3 and meta["config"]["seed"] == 4 and meta["formats"] == ["mcap"]
    toml = tmp_path / "c.toml"
    toml.write_text('episodes = 1\nmax_steps = 2\nsize = 24\nmodalities = ["state", "rgb"]\nbogus = 1\n')
    r = _mmds("collect", "--config", str(toml), "--out", str(tmp_path / "t"))
    assert r.returncode == 2 and "unknown option 'bogus'" in r.stderr and not (tmp_path / "t").exists()


@pytest.mark.parametrize(("kwargs", "message"), [
    (dict(format=("hdf5",)), "unknown --format 'hdf5'"),
    (dict(episodes=0), "--episodes must be at least 1, got 0"),
    (dict(policy="/nonexistent/ckpt"), "no policy.json there"),
    (dict(noise=-1.0), "--noise must be at least 0, got -1.0"),
    (dict(codec="mpeg2"), "unknown video codec 'mpeg2'"),
    (dict(cameras=("top",)), "unknown camera 'top'"),
])
def test_bad_options_are_clear_and_write_nothing(tmp_path, kwargs, message):
    cfg = CollectConfig(out=str(tmp_path / "ds"), **dict(BASE, **kwargs))
    with pytest.raises(MmdsError, match=message.replace("(", r"\(").replace(".", r"\.")):
        collect(cfg)
    assert not (tmp_path / "ds").exists()


def test_occupied_folders_and_changed_resume_options(dataset, tmp_path):
    cfg, root, _ = dataset
    with pytest.raises(MmdsError, match="already holds a collection: add --resume"):
        collect(CollectConfig(out=str(root), format=("lerobot", "mcap"), **BASE))
    with pytest.raises(MmdsError, match="option size was 32 and is now 48"):
        collect(CollectConfig(out=str(root), format=("lerobot", "mcap"), resume=True, **dict(BASE, size=48)))
    (tmp_path / "x.txt").write_text("mine")
    with pytest.raises(MmdsError, match="holds no mmds collection"):
        collect(CollectConfig(out=str(tmp_path), **BASE))
    # resuming a complete collection with the same count records nothing
    again = collect(CollectConfig(out=str(root), format=("lerobot", "mcap"), resume=True, **BASE))
    assert again["new_episodes"] == 0 and again["episodes"] == 2


def test_full_disk_gives_a_clear_error_and_no_complete_looking_dataset(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        cfg = CollectConfig(out=str(mnt / "ds"), **dict(BASE, episodes=50, max_steps=20, size=64,
                                                         format=("lerobot", "mcap")))
        with pytest.raises(MmdsError, match="disk full while writing to .*: free some space, then run again"):
            collect(cfg)
        assert layout.read_mmds_json(mnt / "ds") is None  # nothing claims to be complete
        assert not list((mnt / "ds").rglob("*.partial"))
        for staged in layout.finished_staged(mnt / "ds").values():
            assert open_dataset(staged / "lerobot").meta.total_episodes == 1
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_policies_ou_checkpoint_and_noise(tmp_path):
    from mmds.policies import LinearPolicy, OUPolicy, RandomPolicy

    env = make_env("dmc:cartpole-swingup", modalities="state", size=16)
    ou, rnd = OUPolicy(env.action_space), RandomPolicy(env.action_space)
    ou.reset(1)
    rnd.reset(1)
    a_ou = np.array([ou.act({})[0] for _ in range(400)])
    a_rn = np.array([rnd.act({})[0] for _ in range(400)])
    assert np.corrcoef(a_ou[:-1], a_ou[1:])[0, 1] > 0.6 > abs(np.corrcoef(a_rn[:-1], a_rn[1:])[0, 1]) + 0.5
    assert a_ou.min() >= -1 and a_ou.max() <= 1
    path = LinearPolicy(np.array([[0.5, 0.0, 1.0, 0.2, -0.3]], np.float32), np.zeros(1, np.float32),
                        env.action_space).save(tmp_path / "ckpt")
    pol = make_policy(str(path), env.action_space)
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(pol.act(obs), np.tanh(np.array([0.5, 0.0, 1.0, 0.2, -0.3]) @ obs["state"]),
                               rtol=1e-5, atol=1e-6)
    noisy = make_policy(str(path), env.action_space, noise=0.3)
    noisy.reset(0)
    acts = np.array([noisy.act(obs)[0] for _ in range(200)])
    assert 0.15 < acts.std() < 0.45 and acts.min() >= -1 and acts.max() <= 1
    cfg = CollectConfig(out=str(tmp_path / "ds"), policy=str(path), modalities=("state",), episodes=1, max_steps=4,
                        format=("mcap",))
    assert collect(cfg)["frames"] == 4


def test_fast_merge_equals_lerobot_aggregate(tmp_path):
    """The commit's fast path gives what lerobot's own aggregate_datasets gives: rows, frames, stats."""
    from mmds.datasets.fast_merge import merge_episodes
    from mmds.datasets.lerobot_io import aggregate
    from mmds.record.recorder import EpisodeRecorder

    cfg = CollectConfig(out=str(tmp_path / "st"), **dict(BASE, episodes=3))
    rec = EpisodeRecorder(cfg, tmp_path / "st")
    for i in range(3):
        rec.record(i)
    srcs = [p / "lerobot" for p in layout.finished_staged(tmp_path / "st").values()]
    merge_episodes(None, srcs[:2], tmp_path / "fast1")
    merge_episodes(tmp_path / "fast1", srcs[2:], tmp_path / "fast")  # appending to a merged dataset
    aggregate(srcs, tmp_path / "ref")
    a, b = open_dataset(tmp_path / "ref"), open_dataset(tmp_path / "fast")
    assert a.meta.total_episodes == b.meta.total_episodes == 3 and len(a) == len(b) == 18
    for col in a.hf_dataset.column_names:
        np.testing.assert_array_equal(np.stack(a.hf_dataset[col]), np.stack(b.hf_dataset[col]), err_msg=col)
    for i in (0, 6, 11, 17):
        for k, v in a[i].items():
            if hasattr(v, "numpy"):
                np.testing.assert_array_equal(v.numpy(), b[i][k].numpy(), err_msg=f"{i} {k}")
    sa = json.loads((tmp_path / "ref" / "meta" / "stats.json").read_text())
    sb = json.loads((tmp_path / "fast" / "meta" / "stats.json").read_text())
    for k in sa:
        for s in sa[k]:
            np.testing.assert_allclose(np.array(sa[k][s], float), np.array(sb[k][s], float), rtol=1e-5, atol=1e-6)


def test_info_view_validate_errors_name_the_problem(dataset, tmp_path):
    from mmds.datasets.info import dataset_info
    from mmds.datasets.view import view

    with pytest.raises(MmdsError, match=r"is not an mmds dataset \(no meta/mmds.json\): pass the folder given to"):
        dataset_info(tmp_path)
    _, root, _ = dataset
    with pytest.raises(MmdsError, match="--episode 5 is out of range: the dataset has episodes 0..1"):
        view(root, episode=5)
    rep = validate(tmp_path / "missing")
    assert not rep.ok and rep.errors == [f"{tmp_path / 'missing'} is not a folder"]
