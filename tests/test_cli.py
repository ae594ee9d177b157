"""The command line: version, help, the demo's outputs, and one-line errors with nothing left on disk."""

import json
import subprocess
import sys

import pytest

import mmds


def mmds_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mmds", *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_version_and_help():
    r = mmds_cli("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"mmds {mmds.__version__}"
    r = mmds_cli("--help")
    assert r.returncode == 0 and "demo" in r.stdout and "envs" in r.stdout
    r = mmds_cli("envs")
    assert r.returncode == 0 and "dmc:cheetah-run" in r.stdout and "midnight" in r.stdout


def test_demo_records_every_stream(tmp_path):
    from mmds.datasets.lerobot_io import open_dataset

    out = tmp_path / "demo"
    r = mmds_cli("demo", "--out", str(out), "--episodes", "2", "--max-steps", "6", "--size", "64",
                 "--cameras", "fixed,lookatcart", "--pretrain-steps", "2", "--eval-frames", "16", "--seeds", "1",
                 "--eval-episodes", "1")
    assert r.returncode == 0, r.stderr
    assert f"dataset:       {out / 'dataset'}" in r.stdout and "contact sheet:" in r.stdout
    # the pipeline: a2c pretrained on the first camera's RGB + depth, evaluated frozen vs scratch, reported
    assert f"encoder:       {out / 'pretrain' / 'a2c' / 'encoder'} (feature spread" in r.stdout
    assert f"report:        {out / 'report' / 'report.md'}" in r.stdout
    # 2 steps leave a2c collapsed or offset-dominated: the demo says so plainly, with the budget that avoids it
    assert "note: the a2c encoder is" in r.stdout and "3000 steps" in r.stdout
    assert "not a2c" in json.loads((out / "demo.json").read_text())["collapse_note"]
    enc = json.loads((out / "pretrain" / "a2c" / "encoder" / "encoder.json").read_text())
    assert list(enc["streams"]) == ["observation.images.fixed", "observation.images.fixed_depth"]
    rows = json.loads((out / "report" / "report.json").read_text())["rows"]
    assert [(x["run"], x["condition"]) for x in rows] == [
        ("a2c (frozen, sac)", "normal"), ("a2c (frozen, sac)", "midnight"), ("scratch (sac)", "normal"),
        ("scratch (sac)", "midnight")]
    assert (out / "eval" / "scratch" / "seed_0" / "policy" / "policy.json").is_file()
    summary = json.loads((out / "demo.json").read_text())
    assert summary["episodes"] == 2 and summary["frames"] == 12 and summary["versions"]["mujoco"] == "4.0.1"
    stages = summary["stages"]  # every stage timed, so a regression shows in demo.json and the last lines
    assert list(stages) == ["recording", "view", "pretrain a2c", "eval a2c-frozen", "eval scratch", "report", "total"]
    parts = sum(v for k, v in stages.items() if k != "total")
    assert all(v >= 0 for v in stages.values()) and stages["total"] >= parts - 0.1
    assert "stages:        recording " in r.stdout
    meta = json.loads((out / "dataset" / "meta" / "mmds.json").read_text())
    assert meta["config"]["seed"] == 0 and meta["spec"]["condition"]["name"] == "normal"
    assert meta["command"][1:3] == ["demo", "--out"]
    assert (out / "episode-000000.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "episode-000000.mp4").stat().st_size > 0
    ds = open_dataset(out / "dataset")
    item = ds[7]
    assert item["observation.images.lookatcart"].shape == (3, 64, 64)
    assert item["observation.images.fixed_depth"].shape == (1, 64, 64)
    assert enc["arch"] == "conv4" and enc["kwargs"]["input_norm"]  # the demo's encoder with A2C Table 1's Normalize
    seeds = json.loads((out / "eval" / "scratch" / "config.json").read_text())["config"]
    assert seeds["parallel"] == 1 and seeds["size"] == 64  # one seed: no second process
    assert sorted(p.name for p in (out / "dataset" / "mcap").iterdir()) == ["episode-000000.mcap",
                                                                          "episode-000001.mcap"]
    assert (out / "dataset" / "events" / "lookatcart" / "episode-000001.parquet").is_file()
    # idempotent: running again replaces the earlier demo
    assert mmds_cli("demo", "--out", str(out), "--episodes", "1", "--max-steps", "3", "--size", "32",
                    "--record-only").returncode == 0
    assert json.loads((out / "demo.json").read_text())["frames"] == 3 and not (out / "report").exists()
    assert not (out / "dataset" / "mcap" / "episode-000001.mcap").exists()


@pytest.mark.parametrize(("args", "message"), [
    (["--env", "dmc:cartpole-swimup"], "error: unknown task 'dmc:cartpole-swimup'"),
    (["--cameras", "top"], "error: unknown camera 'top'"),
    (["--modalities", "rgb,lidar"], "error: unknown modality 'lidar'"),
    (["--size", "0"], "error: --size: expected N or WxH pixels"),
    (["--episodes", "0"], "error: --episodes must be at least 1, got 0"),
    (["--pretrain-steps", "0"], "error: --pretrain-steps must be at least 1, got 0"),
])
def test_demo_bad_options_are_one_line_and_write_nothing(tmp_path, args, message):
    out = tmp_path / "demo"
    r = mmds_cli("demo", "--out", str(out), *args)
    assert r.returncode == 2
    assert r.stderr.strip().startswith(message) and len(r.stderr.strip().splitlines()) == 1
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_demo_refuses_a_foreign_non_empty_folder(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    r = mmds_cli("demo", "--out", str(tmp_path), "--max-steps", "2")
    assert r.returncode == 2 and "is not an mmds demo" in r.stderr
    assert (tmp_path / "precious.txt").read_text() == "keep me"
