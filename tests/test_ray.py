"""Ray backends on a real two-node cluster (loopback only, see loopback_ray): collection equal to the
local backend byte for byte (staged on the shared folder or returned through the object store), a
killed node's episodes re-run, a two-run sweep equal to the local one and resumed; and the errors
and hostile worker replies that need no cluster."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mmds.datasets import layout
from mmds.datasets.validate import validate
from mmds.errors import MmdsRuntimeError

sys.path.insert(0, str(Path(__file__).parent))
from loopback_ray import LoopbackCluster, unavailable  # noqa: E402

EPISODES, STEPS = 10, 40
COLLECT = ["collect", "--size", "32", "--modalities", "rgb,depth,events,state", "--format", "lerobot,mcap",
           "--seed", "7", "--episodes", str(EPISODES), "--max-steps", str(STEPS)]
SCHEDULING = ("backend", "ray_address", "ray_num_cpus", "ray_num_gpus", "ray_staging", "workers", "out")


@pytest.fixture(scope="module")
def cluster():
    why = unavailable()
    if why:
        pytest.skip(f"no loopback Ray cluster: {why}")
    with LoopbackCluster(head_cpus=2, node_cpus=2) as c:
        yield c


def _mmds(*args, **kw):
    return subprocess.run([sys.executable, "-m", "mmds", *args], capture_output=True, text=True, timeout=600, **kw)


def _same_dataset(a: Path, b: Path) -> None:
    """Every file byte for byte; meta/mmds.json equal but for how it was scheduled (backend, command line)."""
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and ".mmds" not in p.parts)
    fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file() and ".mmds" not in p.parts)
    assert fa == fb
    for rel in fa:
        if rel != Path("meta/mmds.json"):
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    ma, mb = (json.loads((r / "meta/mmds.json").read_text()) for r in (a, b))
    for m in (ma, mb):
        m.pop("command")
        for k in SCHEDULING:
            m["config"].pop(k)
    assert ma == mb


@pytest.fixture(scope="module")
def local_reference(tmp_path_factory):
    """The dataset of ``--backend local --workers 2`` with the options every Ray collection here uses."""
    out = tmp_path_factory.mktemp("local") / "ds"
    r = _mmds(*COLLECT, "--workers", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def test_collect_through_the_object_store_is_the_local_dataset(cluster, local_reference, tmp_path):
    out = tmp_path / "ray"
    r = cluster.mmds(*COLLECT, "--workers", "2", "--backend", "ray", "--ray-address", cluster.address,
                     "--ray-staging", "object-store", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)  # nothing of Ray's on stdout
    assert summary["frames"] == EPISODES * STEPS and summary["ray_nodes"] == 2  # SPREAD: a recorder per node
    assert validate(out).ok
    _same_dataset(local_reference, out)
    assert not (out / ".mmds/staging/.ray-driver").exists()
    # a request no node can hold is refused at once (Ray would leave it pending forever), nothing written
    r = cluster.mmds(*COLLECT, "--backend", "ray", "--ray-address", cluster.address, "--ray-num-gpus", "1",
                     "--out", str(tmp_path / "gpu"))
    assert r.returncode == 2 and "no node of the cluster has that" in r.stderr.splitlines()[-1], r.stderr
    assert not (tmp_path / "gpu").exists()


def test_sweep_on_ray_is_the_local_sweep_and_resumes(cluster, tmp_path):
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text("seeds: 1\nresources: {cpus: 1}\n"
                     "defaults: {env: 'dmc:cartpole-balance', frames: 300, eval_every: 150, eval_episodes: 1,\n"
                     "           options: {batch_size: 16, hidden: 32, seed_steps: 100}}\n"
                     "grid: {encoder: [state, blind]}\n")
    r = cluster.mmds("sweep", str(sweep), "--out", str(tmp_path / "ray"), "--backend", "ray", "--ray-address",
                     cluster.address, "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    ray_s = json.loads(r.stdout)
    assert ray_s["backend"] == "ray" and not ray_s["failed"]
    assert {k: v["status"] for k, v in ray_s["jobs"].items()} == {
        "seed:state:seed_0": "done", "seed:blind:seed_0": "done", "run:state": "done", "run:blind": "done"}
    r = _mmds("sweep", str(sweep), "--out", str(tmp_path / "local"), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    local_s = json.loads(r.stdout)
    for name in ("state", "blind"):
        a, b = (json.loads((tmp_path / w / "runs" / name / "summary.json").read_text()) for w in ("ray", "local"))
        assert a["final_return"] == b["final_return"] and a["seeds"] == [0]
        for f in ("config.json", "curves.png", "seed_0/metrics.jsonl", "seed_0/checkpoint.pt",
                  "seed_0/policy/policy.json"):  # the run folder `mmds eval` writes
            assert (tmp_path / "ray" / "runs" / name / f).is_file(), f
    assert [r["mean"] for r in ray_s["report"]["rows"]] == [r["mean"] for r in local_s["report"]["rows"]]
    assert (tmp_path / "ray/report/report.md").is_file() and (tmp_path / "ray/report/curves.png").is_file()
    # re-submitted (run folders are the same whichever backend wrote them): a larger budget continues each
    # seed from its checkpoint, then everything finished is skipped
    r = _mmds("sweep", str(sweep), "--out", str(tmp_path / "ray"), "--set", "defaults.frames=450", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["jobs"]["seed:state:seed_0"]["status"] == "done"
    rows = [json.loads(x) for x in (tmp_path / "ray/runs/state/seed_0/metrics.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in rows] == [0, 150, 300, 450]
    r = _mmds("sweep", str(sweep), "--out", str(tmp_path / "ray"), "--set", "defaults.frames=450")
    assert r.returncode == 0 and "0 jobs run, 2 finished before" in r.stdout, r.stdout + r.stderr[-2000:]


def test_a_killed_node_loses_only_its_episodes_in_flight(cluster, local_reference, tmp_path):
    """Shared staging (both nodes see tmp_path); the second node's raylet is killed after two episodes.
    Last of the cluster tests: the second node stays dead."""
    out = tmp_path / "ray"
    proc = cluster.popen([sys.executable, "-m", "mmds", *COLLECT, "--workers", "2", "--backend", "ray",
                          "--ray-address", cluster.address, "--out", str(out), "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and len(layout.finished_staged(out)) < 2 and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None and cluster.kill_node2() == 1
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    assert json.loads(stdout)["episodes"] == EPISODES
    assert validate(out).ok
    _same_dataset(local_reference, out)


# ---- no cluster needed -------------------------------------------------------------------------------
def test_unreachable_cluster_and_bad_ray_options_are_one_line(tmp_path):
    pytest.importorskip("ray")
    t = time.perf_counter()
    r = _mmds(*COLLECT, "--backend", "ray", "--ray-address", "127.0.0.1:9", "--out", str(tmp_path / "a"))
    assert r.returncode == 1 and r.stderr.startswith("error: cannot reach the Ray cluster at 127.0.0.1:9"), r.stderr
    assert "Traceback" not in r.stderr and time.perf_counter() - t < 60 and not (tmp_path / "a").exists()
    r = _mmds(*COLLECT, "--backend", "ray", "--ray-address", "auto", "--out", str(tmp_path / "c"),
              env={k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"})
    last = r.stderr.splitlines()[-1]  # none at all, or (the loopback cluster's raylet found) one not reachable here
    assert r.returncode == 1 and ("no Ray cluster" in last or "cannot reach the Ray cluster" in last), r.stderr
    assert not (tmp_path / "c").exists()
    for extra, msg in ((["--ray-staging", "nfs"], "unknown --ray-staging 'nfs'"),
                       (["--backend", "slurm"], "unknown --backend 'slurm': choose local or ray"),
                       (["--ray-address", "head-node"], "--ray-address 'head-node': give auto or HOST:PORT")):
        r = _mmds(*COLLECT, "--backend", "ray", *extra, "--out", str(tmp_path / "b"))
        assert r.returncode in (1, 2) and msg in r.stderr.splitlines()[0], r.stderr
        assert not (tmp_path / "b").exists() or not any((tmp_path / "b").iterdir())


def test_a_worker_that_cannot_start_is_named_by_its_own_error():
    from mmds.record.ray_actors import init_cause

    text = ("The actor died because of an error raised in its creation task, ray::Recorder.__init__()\n"
            "  File \"x.py\", line 3, in __init__\n    raise MmdsRuntimeError(...)\n"
            "mmds.errors.MmdsRuntimeError: --ray-staging shared: /data is not visible on this node (n2)")
    assert init_cause(text) == "--ray-staging shared: /data is not visible on this node (n2)"
    assert init_cause("...\nRuntimeError: Cannot initialize a headless EGL display.") == \
        "RuntimeError: Cannot initialize a headless EGL display."


def test_episode_files_returned_by_a_worker_stay_inside_staging(tmp_path):
    from mmds.record.ray_actors import write_returned

    root = tmp_path / "ds"
    good = [("episode.json", b"{}"), ("lerobot/meta/info.json", b"{}")]
    write_returned(root, 3, good)
    assert (layout.staging_dir(root) / "episode-000003" / "lerobot/meta/info.json").read_bytes() == b"{}"
    for bad in ("../../outside", "/etc/evil", "events/../../x", "a\\b", "", "."):
        with pytest.raises(MmdsRuntimeError, match="file name"):
            write_returned(root, 4, [("episode.json", b"{}"), (bad, b"boom")])
    with pytest.raises(MmdsRuntimeError, match="non-bytes"):
        write_returned(root, 4, [("episode.json", "text")])
    with pytest.raises(MmdsRuntimeError, match="without its episode.json"):
        write_returned(root, 4, [("lerobot/x", b"")])
    for bad in ([("episode.json",)], ["episode.json"], {"episode.json": b""}):
        with pytest.raises(MmdsRuntimeError, match="implausible"):
            write_returned(root, 4, bad)
    assert not (tmp_path / "outside").exists() and not list(tmp_path.rglob("evil"))
    assert set(layout.finished_staged(root)) == {3}
