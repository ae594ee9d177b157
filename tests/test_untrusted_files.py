"""Untrusted inputs, round two (issue 22): YAML from users is bounded (no anchors / aliases, size, values,
depth), and a dataset's ``.mmds`` folders are refused when they are links or leave the dataset; the cache
deletes only the folders it made."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mmds.errors import MmdsError
from mmds.userfiles import MAX_YAML_DEPTH, MAX_YAML_NODES, load_yaml

# a 390-byte "billion laughs": 9 levels of 9 references expand to 9^9 values
BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{n}: &{n} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n" for p, n in zip("abcdefgh", "bcdefghi"))


def _mmds(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mmds", *map(str, args)], capture_output=True, text=True,
                          timeout=300, cwd=cwd)


def _one_line(r, code: int, match: str) -> None:
    assert r.returncode == code, (r.returncode, r.stderr[-2000:])
    assert r.stderr.startswith("error: ") and match in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


@pytest.mark.parametrize("text,match", [
    (BOMB, "anchors and aliases"),
    ("a: &x 1\nb: 2\n", "anchors and aliases"),
    ("[" * (MAX_YAML_DEPTH + 5) + "]" * (MAX_YAML_DEPTH + 5), "nested more than"),
    ("[" + ", ".join(["1"] * (MAX_YAML_NODES + 10)) + "]", "more than 100000 values"),
    ("x" * (1 << 20 + 1), "characters, more than"),
    ("a: [", "not valid YAML"),
])
def test_yaml_is_bounded_before_it_expands(text, match):
    t0 = time.perf_counter()
    with pytest.raises(MmdsError, match=match) as e:
        load_yaml(text, "the file")
    assert "\n" not in str(e.value) and str(e.value).startswith("the file: ")
    assert time.perf_counter() - t0 < 10  # refused while reading, not after expanding
    assert load_yaml("a: [1, 2]\nb: {c: x}\n", "ok") == {"a": [1, 2], "b": {"c": "x"}}


def test_a_config_a_sweep_file_and_an_import_map_with_aliases_are_one_line_errors(tmp_path):
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(BOMB)
    r = _mmds("collect", "--config", bomb, "--out", tmp_path / "d")
    _one_line(r, 2, f"--config {bomb}: YAML anchors and aliases")
    assert not (tmp_path / "d").exists()
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text("out: " + str(tmp_path / "s") + "\nseeds: &n 1\nruns: {a: {encoder: state, seeds: *n}}\n")
    r = _mmds("sweep", sweep)
    _one_line(r, 2, f"sweep file {sweep}: YAML anchors and aliases")
    assert not (tmp_path / "s").exists()
    r = _mmds("sweep", sweep, "--set", "seeds=&a 2")
    assert r.returncode == 2 and "anchors" in r.stderr
    from mmds.rosimport.mapping import load_map

    m = tmp_path / "map.yaml"
    m.write_text("format: mmds-import-map/1\nstreams: &s {/a: rgb}\nextra: *s\n")
    with pytest.raises(MmdsError, match=f"--map {m}: YAML anchors and aliases"):
        load_map(m, {"/a": "sensor_msgs/msg/Image"})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from mmds.record import CollectConfig, collect

    root = tmp_path_factory.mktemp("ds") / "d"
    collect(CollectConfig(out=str(root), episodes=1, max_steps=4, size=16, modalities=("rgb", "state")))
    return root


def _victim(tmp_path: Path) -> Path:
    victim = tmp_path / "victim"
    for name in ("photos", "0123456789abcdef", "work"):
        (victim / name).mkdir(parents=True)
        (victim / name / "keep.txt").write_text("mine")
    return victim


@pytest.mark.parametrize("link", [".mmds", ".mmds/cache"])
def test_a_linked_state_or_cache_folder_is_refused_and_its_target_untouched(dataset, tmp_path, link):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(dataset, root, symlinks=True)
    shutil.rmtree(root / ".mmds", ignore_errors=True)
    victim = _victim(tmp_path)
    (root / link).parent.mkdir(parents=True, exist_ok=True)
    os.symlink(victim, root / link)
    commands = [["cache", root]] + ([["validate", root, "--repair"]] if link == ".mmds" else [])  # validate: no cache
    for args in commands:
        _one_line(_mmds(*args), 2, "is a symbolic link: mmds writes and deletes only inside the dataset")
    assert sorted(p.name for p in victim.iterdir()) == ["0123456789abcdef", "photos", "work"]
    assert all((victim / n / "keep.txt").read_text() == "mine" for n in ("photos", "0123456789abcdef", "work"))


def test_a_rebuilt_cache_deletes_only_the_caches_mmds_made(dataset, tmp_path):
    import shutil

    from mmds.datasets.cache import CACHE_FORMAT, cache_dir, load_cache

    root = tmp_path / "copy"
    shutil.copytree(dataset, root, symlinks=True)
    folder = cache_dir(root)
    folder.mkdir(parents=True, exist_ok=True)
    old = folder / "00000000deadbeef"  # an earlier cache of this dataset: mmds' name and marker
    old.mkdir()
    (old / "cache.json").write_text(json.dumps({"format": CACHE_FORMAT}))
    lookalike = folder / "1111111111111111"  # a fingerprint's name without mmds' marker
    lookalike.mkdir()
    (lookalike / "notes.txt").write_text("mine")
    other = folder / "somebody-elses"
    other.mkdir()
    dead_build = folder / "2222222222222222.tmp-999999999-abcdef01"  # a build whose process is gone
    dead_build.mkdir()
    c = load_cache(root)
    assert c.n_frames == 4
    assert not old.exists() and not dead_build.exists()
    assert (lookalike / "notes.txt").read_text() == "mine" and other.is_dir()


def test_workers_are_capped_by_the_cpus_and_memory_available(tmp_path):
    from mmds import perf

    cpus = perf.available_cpus()
    n, note = perf.worker_cap(cpus + 50, 1, "--workers")
    assert n == cpus and note == f"--workers {cpus + 50} lowered to {cpus} ({cpus} CPUs available)"
    assert perf.worker_cap(1, 1, "--workers") == (1, None)
    mem = perf.available_memory()
    assert mem is not None and mem > 0
    n, note = perf.worker_cap(cpus, mem, "--parallel")  # room for one worker only
    assert n == 1 and (cpus == 1 and note is None or "GiB of memory free" in note)
    r = _mmds("collect", "--env", "dmc:cartpole-balance", "--episodes", "2", "--max-steps", "3", "--size", "16",
              "--modalities", "state", "--workers", "512", "--out", tmp_path / "d")
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"note: --workers 512 lowered to {min(cpus, 512)}" in r.stderr, r.stderr


# ---- view: outputs replace links, never write through them (finding 6) -----------------------------
def test_view_replaces_linked_outputs_and_refuses_a_linked_views_folder(dataset, tmp_path):
    import shutil

    from mmds.datasets.view import view

    root = tmp_path / "copy"
    shutil.copytree(dataset, root, symlinks=True)
    victims = [tmp_path / "victim.txt", tmp_path / "victim2.txt"]
    for v in victims:
        v.write_text("mine")
    (root / "views").mkdir(exist_ok=True)
    for v, ext in zip(victims, ("mp4", "png"), strict=True):
        (root / "views" / f"episode-000000.{ext}").unlink(missing_ok=True)
        (root / "views" / f"episode-000000.{ext}").symlink_to(v)
    out = view(root, 0)
    assert all(v.read_text() == "mine" for v in victims)
    for key in ("video", "contact_sheet"):
        p = Path(out[key])
        assert not p.is_symlink() and p.stat().st_size > 100, key
    assert sorted(p.name for p in (root / "views").iterdir()) == ["episode-000000.mp4", "episode-000000.png"]
    shutil.rmtree(root / "views")
    (tmp_path / "elsewhere").mkdir()
    (root / "views").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(MmdsError, match="is a symbolic link"):
        view(root, 0)
    assert not list((tmp_path / "elsewhere").iterdir())


# ---- a cache that came with the dataset is never used (finding 10) -----------------------------------
def test_a_cache_shipped_inside_the_dataset_is_rebuilt_not_trusted(dataset, tmp_path):
    import shutil

    import numpy as np

    from mmds.datasets.cache import fingerprint, load_cache

    publisher = tmp_path / "publisher"
    shutil.copytree(dataset, publisher, symlinks=True)
    c = load_cache(publisher)
    key = "observation.state"
    real = np.array(c.arrays[key][0])
    arr = np.load(c.path / f"{key}.npy")
    arr[:] = 1234.5
    np.save(c.path / f"{key}.npy", arr)  # poisoned: names, sizes, mtimes of the dataset's files unchanged
    victim = tmp_path / "victim"
    shutil.copytree(publisher, victim, symlinks=True)  # copy2 keeps mtimes, as tar does
    assert fingerprint(victim) == fingerprint(publisher) == c.path.name
    got = load_cache(victim)
    assert got.path.name == c.path.name and np.array_equal(got.arrays[key][0], real)
    assert load_cache(victim, build=False).path == got.path  # built here: used as it is


def test_a_cache_larger_than_the_free_disk_is_refused_before_writing(dataset, tmp_path, monkeypatch):
    import shutil
    import types

    from mmds.datasets import cache

    root = tmp_path / "copy"
    shutil.copytree(dataset, root, symlinks=True, ignore=shutil.ignore_patterns(".mmds"))
    monkeypatch.setattr(cache.shutil, "disk_usage", lambda p: types.SimpleNamespace(total=1 << 30, used=0, free=100))
    with pytest.raises(MmdsError, match=r"needs \d+\.\d MiB, .* has 0\.0 MiB free"):
        cache.build_cache(root)
    assert [p.name for p in cache.cache_dir(root).iterdir()] == []
