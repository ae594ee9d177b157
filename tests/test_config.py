"""mmds.config: one constructor for the command line, --config files, sweep files and --resume, so a
misspelt key, a value of the wrong kind or a bad value gets the same one-line error from each."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from dataclasses import dataclass

import pytest

from mmds.config import from_dict, opt, parse_values, to_dict
from mmds.datasets import layout
from mmds.datasets.meta import DatasetMeta, parse_meta
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.kinds import CSV, FRAMES, KV, SIZE
from mmds.record.config import CollectConfig
from mmds.rosimport.config import ImportConfig


@dataclass
class Toy:
    LABEL = "toy"

    frames: int = opt(1000, "Frames.", kind=FRAMES, bounds=(1, None))
    size: int | tuple[int, int] | None = opt(None, "Size.", kind=SIZE)
    streams: tuple[str, ...] = opt(("rgb",), "Streams.", kind=CSV)
    options: dict = opt({}, "Options.", kind=KV)
    lr: float | None = opt(None, "Learning rate.", bounds=(0, 1))
    flag: bool = opt(False, "A flag.")

    def check(self) -> Toy:
        if "bad" in self.streams:
            raise MmdsError("--streams: bad is not a stream")
        return self


@pytest.mark.parametrize(("data", "want"), [
    ({"frames": "100k"}, {"frames": 100_000}),
    ({"frames": 2.5e5}, {"frames": 250_000}),
    ({"size": "160x128"}, {"size": (128, 160)}),
    ({"size": [96, 128]}, {"size": (96, 128)}),
    ({"size": 84}, {"size": 84}),
    ({"streams": "rgb, depth"}, {"streams": ("rgb", "depth")}),
    ({"streams": ["rgb", "depth"]}, {"streams": ("rgb", "depth")}),
    ({"options": ["a=1", "b=x", "c=[1,2]"]}, {"options": {"a": 1, "b": "x", "c": [1, 2]}}),
    ({"options": {"queue-size": 4}}, {"options": {"queue_size": 4}}),
    ({"lr": "1e-3", "flag": "true"}, {"lr": 1e-3, "flag": True}),
    ({"lr": None}, {"lr": None}),
])
def test_kinds_read_text_and_parsed_values_alike(data, want):
    assert parse_values(Toy, data) == want


@pytest.mark.parametrize(("data", "message"), [
    ({"framse": 1}, "x: unknown option 'framse' for toy: choose from flag, frames, lr, options, size, streams"),
    ({"frames": "ten"}, "x: frames: expected a frame count such as 100k, 500000 or 1M, got 'ten'"),
    ({"frames": True}, "x: frames: expected a frame count"),
    ({"frames": 0}, "x: frames must be at least 1, got 0"),
    ({"size": "0x3"}, "x: size: expected N or WxH pixels"),
    ({"size": [1, 2, 3]}, "x: size: expected N or WxH pixels"),
    ({"streams": {"a": 1}}, "x: streams: expected a comma-separated list"),
    ({"options": ["novalue"]}, "x: options: expected key=value options"),
    ({"options": {"deep": functools.reduce(lambda acc, _: [acc], range(12), 1)}}, "x: options: expected"),
    ({"lr": 2}, "x: lr must be at most 1, got 2.0"),
    ({"lr": float("nan")}, "x: lr: expected a number"),
    ({"flag": "yes"}, "x: flag: expected true or false, got 'yes'"),
    ({"streams": ["bad"]}, "x: --streams: bad is not a stream"),
    ("frames: 3", "x: expected a mapping of option names to values"),
])
def test_bad_values_are_one_line_naming_the_key(data, message):
    with pytest.raises(MmdsError) as info:
        from_dict(Toy, data, "x")
    assert str(info.value).startswith(message) and "\n" not in str(info.value)


def test_to_dict_round_trips():
    cfg = from_dict(Toy, {"frames": "2k", "size": "160x128", "streams": "a,b", "options": ["k=1"]})
    assert from_dict(Toy, json.loads(json.dumps(to_dict(cfg)))) == cfg


def _cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mmds", *args], capture_output=True, text=True, cwd=cwd)


def test_the_same_error_from_the_command_line_a_config_file_and_a_sweep(tmp_path):
    """A bad value reads the same from each source; only the place it came from differs."""
    r = _cli("collect", "--max-steps", "lots", "--out", str(tmp_path / "a"))
    (tmp_path / "c.yaml").write_text("max_steps: lots\n")
    f = _cli("collect", "--config", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "b"))
    (tmp_path / "s.yaml").write_text("datasets:\n  d: {max_steps: lots}\n")
    s = _cli("sweep", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "sw"))
    assert r.returncode == f.returncode == s.returncode == 2
    assert r.stderr.strip() == "error: --max-steps: expected a whole number, got 'lots'"
    assert f.stderr.strip() == f"error: --config {tmp_path / 'c.yaml'}: max_steps: expected a whole number, got 'lots'"
    assert s.stderr.strip().endswith("dataset d: max_steps: expected a whole number, got 'lots'")
    assert len(s.stderr.strip().splitlines()) == 1
    (tmp_path / "c.yaml").write_text("max_stesp: 3\n")
    f = _cli("collect", "--config", str(tmp_path / "c.yaml"))
    assert f.returncode == 2 and "unknown option 'max_stesp' for `mmds collect`" in f.stderr
    assert not any((tmp_path / n).exists() for n in ("a", "b", "sw"))


def test_command_line_wins_over_the_config_file_and_defaults_come_from_the_config(tmp_path):
    from typer.testing import CliRunner

    from mmds.cli.app import app

    (tmp_path / "c.yaml").write_text("episodes: 7\nmax-steps: 9\nsize: 160x128\n")
    seen = {}
    import mmds.record

    real = mmds.record.__getattr__

    def fake(name):  # stop right after the config is built: this test is about the options only
        if name == "collect":
            def capture(cfg, progress=None):
                seen["cfg"] = cfg
                raise MmdsError("stop")
            return capture
        return real(name)

    mmds.record.__getattr__ = fake
    try:
        r = CliRunner().invoke(app, ["collect", "--config", str(tmp_path / "c.yaml"), "--episodes", "3"])
    finally:
        mmds.record.__getattr__ = real
    assert isinstance(r.exception, MmdsError) and str(r.exception) == "stop"
    cfg = seen["cfg"]
    assert (cfg.episodes, cfg.max_steps, cfg.size) == (3, 9, (128, 160))
    assert cfg.codec == CollectConfig().codec and cfg.env == CollectConfig().env  # the config's own defaults


def test_help_shows_the_configs_defaults_and_text():
    r = _cli("collect", "--help")
    assert r.returncode == 0
    text = " ".join(r.stdout.split())
    assert "Recorded frames per episode." in text and "[default: 100]" in text
    assert "--env-option" in text and "--no-" not in text


def test_import_config_from_a_file_and_the_command_line_agree():
    a = from_dict(ImportConfig, {"bags": ["x.bag"], "out": "o", "size": "64x48", "gap": 2})
    assert a.size == (48, 64) and a.gap_s == 2.0 and a.bags == ("x.bag",)


# ---- on-disk JSON that mmds reads back: meta/mmds.json ---------------------------------------------
def _meta(**over) -> dict:
    ep = {"episode_index": 0, "seed": 0, "frames": 5, "t_ns_first": 0, "t_ns_last": 400, "event_cameras": [],
          "mcap": False, "events": {}, "bytes": 10}
    meta = layout.dataset_meta({"fps": 12.5, "streams": [], "env": "dmc:cartpole-balance", "profile": "fast",
                                "condition": {"name": "clean", "full_well": float("inf")}}, ["lerobot"], {},
                               ["action"], None, {"mmds": "x"})
    return meta | {"episodes": [ep]} | over


def test_dataset_meta_reads_what_mmds_writes():
    m = parse_meta(json.loads(json.dumps(_meta())), "m")
    assert isinstance(m, DatasetMeta) and m.episodes[0].frames == 5


@pytest.mark.parametrize(("change", "message"), [
    (lambda m: m["episodes"][0].update(frames="5"), "episodes[0]: frames: expected a whole number, got '5'"),
    (lambda m: m["episodes"][0].update(frames=0), "episodes[0]: frames must be at least 1"),
    (lambda m: m["episodes"][0].update(t_ns_last=-1), "t_ns_last is before t_ns_first"),
    (lambda m: m["episodes"][0].update(events={"cam": -3}), "events.cam must be a count"),
    (lambda m: m["episodes"][0].update(surprise=1), "unknown option 'surprise' for an episode record"),
    (lambda m: m["episodes"][0].update(episode_index=4), "episodes[0] has episode_index 4"),
    (lambda m: m.update(episodes={"0": 1}), "episodes: expected a list"),
    (lambda m: m.update(format="other/9"), "format 'other/9': expected mmds-dataset/1"),
    (lambda m: m["spec"].update(fps="fast"), "spec.fps must be a frame rate"),
    (lambda m: m.pop("spec"), "spec is required"),
])
def test_a_damaged_dataset_meta_is_one_line(change, message, tmp_path):
    meta = _meta()
    change(meta)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "mmds.json").write_text(json.dumps(meta))
    with pytest.raises(MmdsRuntimeError) as info:
        layout.read_mmds_json(tmp_path)
    assert message in str(info.value) and "\n" not in str(info.value)
    from mmds.datasets.validate import validate

    rep = validate(tmp_path)
    assert not rep.ok and message in rep.errors[0]


@pytest.mark.parametrize(("bad", "message"), [
    ({"frame_stack": "3"}, "frame_stack: expected a whole number, got '3'"),
    ({"steps": -1}, "steps must be at least 0"),
    ({"normalisation": {"observation.images.fixed": 3}}, "normalisation must map features"),
    ({"planted": 1}, "unknown option 'planted' for an encoder.json"),
])
def test_a_mistyped_encoder_json_is_one_line(tmp_path, bad, message):
    from mmds import encoders

    enc = encoders.build("conv4", {"observation.images.fixed": 3}, (32, 32))
    path = encoders.export(enc, tmp_path / "e", method="curl", frame_stack=1, steps=2)
    assert encoders.load(path).feature_dim == enc.feature_dim
    cfg = json.loads((path / "encoder.json").read_text())
    (path / "encoder.json").write_text(json.dumps(cfg | bad))
    with pytest.raises(MmdsRuntimeError) as info:
        encoders.load(path)
    assert message in str(info.value) and "\n" not in str(info.value)
