"""Untrusted data from shared storage: hostile manifests, planted journals, symlinks, secrets, local
write errors (permissions, full disk) and fsync ordering, through ``mmds pull`` / ``publish`` /
``validate --repair`` where the user meets them (a folder store, and moto's S3 server on loopback)."""

import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from mmds import fsio
from mmds.datasets import hub as H
from mmds.datasets import layout
from mmds.datasets import publish as P
from mmds.datasets.manifest import FORMAT, MANIFEST, check, fingerprint, name_problem, prune
from mmds.errors import MmdsError, MmdsRuntimeError
from test_publish import s3  # noqa: F401 - the moto S3 server fixture

SECRET = b"the outside secret\n"
ORIGINAL = b"sentinel, must stay\n"


def mmds_cli(*args, env=None, prefix=()):
    full_env = dict(os.environ, AWS_MAX_ATTEMPTS="1", **(env or {}))
    return subprocess.run([*prefix, sys.executable, "-m", "mmds", *args], capture_output=True, text=True,
                          timeout=120, env=full_env)


def one_error_line(r) -> str:
    lines = [ln for ln in r.stderr.strip().splitlines() if "━" not in ln]  # a progress bar may come first
    assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def tree(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` (not following symlinks) with file contents, for before/after checks."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        out[rel] = p.read_bytes() if p.is_file() and not p.is_symlink() else None
    return out


def manifest(entries: dict) -> dict:
    """A manifest as ``publish`` writes it (bytes and fingerprint consistent) for ``entries``."""
    total = sum(v["size"] for v in entries.values() if type(v.get("size")) is int)
    return {"format": FORMAT, "files": entries, "fingerprint": fingerprint(entries), "bytes": total,
            "versions": {}, "published_at": "2025-01-01T00:00:00Z", "publisher": "mallory"}


def folder_store(store: Path, files: dict[str, bytes], edit=None) -> Path:
    """A folder store with ``files`` as objects and a manifest listing them, changed by ``edit(files)``."""
    entries = {}
    for name, body in files.items():
        sha = hashlib.sha256(body).hexdigest()
        obj = store / "objects" / sha[:2] / sha
        obj.parent.mkdir(parents=True, exist_ok=True)
        obj.write_bytes(body)
        entries[name] = {"size": len(body), "sha256": sha}
    if edit:
        edit(entries)
    man = manifest(entries)
    (store / MANIFEST).write_text(json.dumps(man))
    return store


@pytest.fixture
def world(tmp_path):
    """tmp_path/outside/{sentinel, secret} (never to be touched), tmp_path/store, tmp_path/out (the pull target)."""
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "sentinel").write_bytes(ORIGINAL)
    (outside / "secret").write_bytes(SECRET)
    return tmp_path


def assert_untouched(world: Path, out: Path) -> None:
    assert tree(world / "outside") == {"sentinel": ORIGINAL, "secret": SECRET}
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()
    assert sorted(p.name for p in world.iterdir() if not p.name.startswith(".")) == ["outside", "store"]


# ---- 1. a hostile manifest: refused whole, before any download ----------------------------------
def _hostile_cases(world: Path) -> dict:
    sentinel = str(world / "outside" / "sentinel")
    return {
        "absolute name": ({"meta/info.json": b"{}", sentinel: b"pwned"}, None, repr(sentinel)),
        "dotdot name": ({"meta/info.json": b"{}", "data/../../outside/sentinel": b"pwned"}, None,
                        "'data/../../outside/sentinel'"),
        "state name": ({"meta/info.json": b"{}",
                        ".mmds/swap.json": json.dumps({"new": str(world / "outside")}).encode()},
                       None, "'.mmds/swap.json'"),
        "non-hex sha256": ({"meta/info.json": b"{}", "data/x": SECRET},
                           lambda e: e["data/x"].update(sha256="../outside/secret"), "'../outside/secret'"),
        "size as string": ({"meta/info.json": b"{}", "data/x": b"12345"},
                           lambda e: e["data/x"].update(size="5"), "size '5'"),
        "negative size": ({"meta/info.json": b"{}", "data/x": b""}, lambda e: e["data/x"].update(size=-1), "size -1"),
        "size as bool": ({"meta/info.json": b"{}", "data/x": b"1"}, lambda e: e["data/x"].update(size=True),
                         "size True"),
    }


@pytest.mark.parametrize("case", ["absolute name", "dotdot name", "state name", "non-hex sha256", "size as string",
                                  "negative size", "size as bool"])
def test_hostile_manifest_is_refused_by_pull(case, world):
    files, edit, shown = _hostile_cases(world)[case]
    folder_store(world / "store", files, edit)
    out = world / "out"
    r = mmds_cli("pull", str(world / "store"), str(out))
    line = one_error_line(r)
    assert r.returncode == 1, r.stderr
    assert shown[:40] in line and "manifest" in line
    assert_untouched(world, out)


def test_hostile_manifest_on_s3_is_refused(s3, world):  # noqa: F811
    body = json.dumps({"new": str(world / "outside")}).encode()
    sha = hashlib.sha256(body).hexdigest()
    s3.put_object(Bucket="mmds", Key=f"hostile/objects/{sha[:2]}/{sha}", Body=body)
    man = manifest({".mmds/swap.json": {"size": len(body), "sha256": sha}})
    s3.put_object(Bucket="mmds", Key=f"hostile/{MANIFEST}", Body=json.dumps(man).encode())
    (world / "store").mkdir()
    r = mmds_cli("pull", "s3://mmds/hostile", str(world / "out"))
    assert r.returncode == 1 and "'.mmds/swap.json' is under .mmds/" in one_error_line(r)
    assert_untouched(world, world / "out")


@pytest.mark.parametrize("name", ["a\\b", "a//b", "./a", "a/./b", "a/", "", "a\x00b", "a\nb", "a\x1b[2Jb",
                                  "a\u2028b", ".MMDS/swap.json", ".mmds", MANIFEST, "a/" + "x" * 300, "\udc80"])
def test_bad_names_are_refused(name):
    man = {"format": FORMAT, "files": {name: {"size": 0, "sha256": "0" * 64}}}  # names are checked first
    with pytest.raises(MmdsRuntimeError, match="file name") as err:
        check(man, "store/mmds-manifest.json")
    assert "\n" not in str(err.value) and "\x00" not in str(err.value) and "\x1b" not in str(err.value)
    assert name_problem("data/chunk-000/file-000.parquet") is None and name_problem("sub/mmds-manifest.json") is None


@pytest.mark.parametrize("edit, match", [
    (lambda m: m.update(files=[]), "'files' is list"),
    (lambda m: m.update(files={"a": "x"}), "entry 'a' is str"),
    (lambda m: m["files"].update({"a/b": {"size": 0, "sha256": "0" * 64}}), "'a' is listed both"),
    (lambda m: m["files"]["a"].update(sha256="A" * 64), "not 64 lowercase hex"),
    (lambda m: m["files"]["a"].update(size=1.0), "size 1.0"),
    (lambda m: m["files"]["a"].update(size=1 << 50), "is not an integer from 0"),
    (lambda m: m.update(bytes=7), "'bytes' is 7"),
    (lambda m: m.update(fingerprint="0" * 64), "fingerprint"),
    (lambda m: m.update(format="other/9"), "unknown format"),
])
def test_bad_manifest_fields_are_refused(edit, match):
    man = manifest({"a": {"size": 0, "sha256": "0" * 64}})
    edit(man)
    with pytest.raises(MmdsRuntimeError, match=match):
        check(man, "m")


def test_damaged_manifest_json_is_one_error(world):
    (world / "store").mkdir()
    for data in (b"[1, 2]", b"{not json", b"[" * 100_000, b'{"format": 1, "format": 2}'):
        (world / "store" / MANIFEST).write_bytes(data)
        with pytest.raises(MmdsRuntimeError, match="manifest|JSON object"):
            P.pull(str(world / "store"), world / "out")
    assert_untouched(world, world / "out")


def test_verify_never_reads_or_deletes_outside(world):
    victim = world / "outside" / "sentinel"
    (world / "part").mkdir()
    man = {"files": {"../outside/sentinel": {"size": 1, "sha256": "0" * 64}}}
    with pytest.raises(MmdsError):
        P._verify(world / "part", man, "store")
    assert victim.read_bytes() == ORIGINAL


# ---- 2. only the listed files: a resumed pull and a Hub snapshot ---------------------------------
def test_resumed_pull_keeps_only_listed_regular_files(world):
    folder_store(world / "store", {"meta/info.json": b"{}", "data/x": b"x"})
    part = world / "out.partial"
    (part / ".mmds").mkdir(parents=True)
    (part / ".mmds" / "swap.json").write_text(json.dumps({"new": str(world / "outside")}))
    (part / "unlisted").write_text("left by someone")
    (part / "data").mkdir()
    os.symlink(world / "outside" / "sentinel", part / "data" / "x")  # a listed name as a link out
    os.symlink(world / "outside", part / "meta")  # a listed folder as a link out
    P.pull(str(world / "store"), world / "out")
    assert tree(world / "out") == {"data": None, "data/x": b"x", "meta": None, "meta/info.json": b"{}"}
    assert not (world / "out" / "meta").is_symlink()
    assert tree(world / "outside") == {"sentinel": ORIGINAL, "secret": SECRET}


def test_hub_snapshot_is_pruned_to_the_manifest(world):
    part = world / "snap.partial"
    files = {"meta/info.json": b"{}", "data/x": b"x"}
    for name, body in {**files, ".mmds/swap.json": b"{}", ".cache/huggingface/x.lock": b"", "extra.bin": b"e"}.items():
        (part / name).parent.mkdir(parents=True, exist_ok=True)
        (part / name).write_bytes(body)
    os.symlink(world / "outside", part / "data" / "link")
    entries = {k: {"size": len(v), "sha256": hashlib.sha256(v).hexdigest()} for k, v in files.items()}
    (part / MANIFEST).write_text(json.dumps(manifest(entries)))
    man = H.checked_snapshot(part, "hf://datasets/someone/ds")
    assert man["files"] == entries
    assert tree(part) == {"data": None, "data/x": b"x", "meta": None, "meta/info.json": b"{}"}
    # a hostile snapshot: refused, and nothing of it stays
    (part / ".mmds").mkdir()
    (part / ".mmds" / "swap.json").write_text("{}")
    entries[".mmds/swap.json"] = {"size": 2, "sha256": hashlib.sha256(b"{}").hexdigest()}
    (part / MANIFEST).write_text(json.dumps(manifest(entries)))
    with pytest.raises(MmdsRuntimeError, match="under .mmds/"):
        H.checked_snapshot(part, "hf://datasets/someone/ds")
    assert not part.exists()
    assert tree(world / "outside") == {"sentinel": ORIGINAL, "secret": SECRET}


def test_prune_never_follows_symlinks(world):
    d = world / "d"
    (d / "keep").mkdir(parents=True)
    (d / "keep" / "f").write_text("f")
    os.symlink(world / "outside", d / "gone")
    os.symlink(world / "outside" / "sentinel", d / "keep" / "g")
    assert sorted(prune(d, {"keep/f", "keep/g", "gone/sentinel"})) == ["gone", "keep/g"]
    assert tree(d) == {"keep": None, "keep/f": b"f"}
    assert tree(world / "outside") == {"sentinel": ORIGINAL, "secret": SECRET}


# ---- 3. the commit journal names only this dataset's own merge folder ----------------------------
def _outside_dataset(folder: Path) -> None:
    (folder / "meta").mkdir(parents=True)
    (folder / "meta" / "info.json").write_text("{}")
    (folder / "data").mkdir()
    (folder / "data" / "sentinel").write_bytes(ORIGINAL)


def test_planted_journal_is_refused_by_repair(tmp_path):
    victim, ds = tmp_path / "victim", tmp_path / "ds"
    _outside_dataset(victim)
    (ds / ".mmds").mkdir(parents=True)
    (ds / ".mmds" / "swap.json").write_text(json.dumps({"new": str(victim)}))
    before = tree(victim)
    r = mmds_cli("validate", "--repair", str(ds))
    line = one_error_line(r)
    assert r.returncode == 1 and "swap.json" in line and "delete" in line and str(victim) in line
    assert tree(victim) == before
    assert not (ds / "meta").exists() and (ds / ".mmds" / "swap.json").is_file()


@pytest.mark.parametrize("plant", ["symlinked merge", "symlinked old", "garbage", "list", "other dataset"])
def test_journal_escapes_are_refused(plant, tmp_path):
    victim, ds = tmp_path / "victim", tmp_path / "ds"
    _outside_dataset(victim)
    (ds / ".mmds").mkdir(parents=True)
    (ds / "meta").mkdir()
    journal = ds / ".mmds" / "swap.json"
    journal.write_text(json.dumps({"new": str(ds / ".mmds" / "merge.tmp")}))
    if plant == "symlinked merge":
        os.symlink(victim, ds / ".mmds" / "merge.tmp")
    elif plant == "symlinked old":
        os.symlink(victim, ds / ".mmds" / "old")
    elif plant == "garbage":
        journal.write_text("{nope")
    elif plant == "list":
        journal.write_text("[]")
    else:  # another dataset's real merge folder
        other = tmp_path / "other" / ".mmds" / "merge.tmp"
        _outside_dataset(other)
        victim = other
        journal.write_text(json.dumps({"new": str(other)}))
    before = tree(victim)
    with pytest.raises(MmdsRuntimeError, match="swap.json"):
        layout.roll_forward(ds)
    assert tree(victim) == before and (ds / "meta").is_dir()


def test_journal_of_a_moved_dataset_rolls_forward(tmp_path):
    ds = tmp_path / "moved"
    merge = ds / ".mmds" / "merge.tmp"
    _outside_dataset(merge)
    (ds / "meta").mkdir()
    (ds / "meta" / "old.json").write_text("{}")
    fsio.write_json_atomic(ds / ".mmds" / "swap.json", {"new": str(tmp_path / "was-here" / ".mmds" / "merge.tmp")})
    layout.roll_forward(ds)
    assert (ds / "meta" / "info.json").is_file() and not (ds / "meta" / "old.json").exists()
    assert (ds / "data" / "sentinel").read_bytes() == ORIGINAL and not merge.exists()


def test_damaged_hash_cache_is_ignored(world):
    src = world / "src"
    (src / "meta").mkdir(parents=True)
    (src / "meta" / "info.json").write_text("{}")
    (src / ".mmds").mkdir()
    st = (src / "meta" / "info.json").stat()
    cache = {"meta/info.json": [st.st_size, st.st_mtime_ns, "../outside/planted"]}
    (src / ".mmds" / "hashes.json").write_text(json.dumps(cache))
    P.publish(src, str(world / "store"), check=False)
    man = json.loads((world / "store" / MANIFEST).read_text())
    assert man["files"]["meta/info.json"]["sha256"] == hashlib.sha256(b"{}").hexdigest()
    assert tree(world / "outside") == {"sentinel": ORIGINAL, "secret": SECRET}
    (src / ".mmds" / "hashes.json").write_text("{damaged")
    assert P.build_manifest(src)["fingerprint"] == man["fingerprint"]


# ---- 4. publishing follows no symlink out of the dataset ----------------------------------------
def _small_dataset(root: Path) -> Path:
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text("{}")
    (root / "data").mkdir()
    (root / "data" / "x.bin").write_bytes(b"x" * 100)
    return root


@pytest.mark.parametrize("link", ["file", "folder"])
def test_publish_refuses_symlinks_out_of_the_dataset(link, world):
    src = _small_dataset(world / "src")
    target = world / "outside" / ("secret" if link == "file" else "")
    os.symlink(target, src / "data" / "leak")
    r = mmds_cli("publish", str(src), str(world / "store"), "--no-validate")
    line = one_error_line(r)
    assert r.returncode == 2 and "data/leak" in line and "symlink" in line and "copy" in line
    assert not (world / "store" / MANIFEST).exists()
    objects = {p.name for p in (world / "store").rglob("*") if p.is_file()}
    assert hashlib.sha256(SECRET).hexdigest() not in objects


def test_symlink_inside_the_dataset_is_published_as_a_file(world):
    src = _small_dataset(world / "src")
    os.symlink("x.bin", src / "data" / "alias.bin")
    P.publish(src, str(world / "store"), check=False)
    P.pull(str(world / "store"), world / "out")
    alias = world / "out" / "data" / "alias.bin"
    assert alias.is_file() and not alias.is_symlink() and alias.read_bytes() == b"x" * 100


# ---- 5. secrets given as --storage-option never appear in messages ------------------------------
def test_storage_option_secrets_never_printed(s3, world):  # noqa: F811
    src = _small_dataset(world / "src")
    wrong = "wrong-secret-d41d8cd98f"
    opts = ["--storage-option", "key=testing-key", "--storage-option", f"secret={wrong}"]
    for r in (mmds_cli("publish", str(src), "s3://mmds/secrets", "--no-validate", *opts),
              mmds_cli("pull", "s3://mmds/secrets", str(world / "copy"), *opts)):
        assert wrong not in r.stdout + r.stderr, r.stderr
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    for endpoint in (f"http://127.0.0.1:{port}", f"http://admin:pw-in-url-93ab@127.0.0.1:{port}x"):
        r = mmds_cli("pull", "s3://mmds/secrets", str(world / "nowhere"), "--storage-option",
                     f"endpoint_url={endpoint}", "--storage-option", "token=tok-5eb63bbbe0", *opts)
        line = one_error_line(r)
        for secret in (wrong, "pw-in-url-93ab", "tok-5eb63bbbe0"):
            assert secret not in r.stdout + r.stderr, line
    opts = {"client_kwargs": {"aws_secret_access_key": "nested-secret-77", "endpoint_url": "http://u:p4ss@h"},
            "password": 123456789}
    exc = RuntimeError("failed with nested-secret-77, 123456789, http://u:p4ss@h/x?X-Amz-Signature=abcdef")
    msg = str(P._store_error(exc, "s3://b/p?token=qs-secret", opts))
    assert not any(s in msg for s in ("nested-secret-77", "123456789", "p4ss", "abcdef")), msg


# ---- 6. local writes are fsynced before their rename --------------------------------------------
def test_local_writes_are_fsynced_before_rename(world, monkeypatch):
    src = _small_dataset(world / "src")
    (src / ".mmds").mkdir()
    events: list[tuple] = []
    real_fsync, real_replace, real_rename = os.fsync, os.replace, os.rename

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def rename(real):
        def f(a, b, *args, **kw):
            events.append(("rename", os.path.abspath(a), os.path.abspath(b)))
            return real(a, b, *args, **kw)
        return f

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", rename(real_replace))
    monkeypatch.setattr(os, "rename", rename(real_rename))
    P.publish(src, str(world / "store"), check=False)  # objects, manifest, hash cache
    P.pull(str(world / "store"), world / "out")  # pulled files
    fsio.write_json_atomic(world / "out" / ".mmds" / "collect.json", {"x": 1})
    renames = [(i, e) for i, e in enumerate(events) if e[0] == "rename"]
    moved = {os.path.basename(e[2]) for _, e in renames}
    assert {MANIFEST, "hashes.json", "x.bin", "info.json", "collect.json"} <= moved, moved
    for i, (_, a, b) in renames:
        if b == str(world / "out"):
            continue  # the folder rename: its files were fsynced, its parent is fsynced after
        assert ("fsync", a) in events[:i], f"{b} renamed before its data was fsynced"
        assert ("fsync", os.path.dirname(b)) in events[i:], f"{os.path.dirname(b)} not fsynced after the rename"
    assert ("fsync", str(world)) in events[renames[-2][0]:]


# ---- 7. a local permission error is not a credentials problem -----------------------------------
def test_unwritable_output_folder_is_named(world):
    folder_store(world / "store", {"meta/info.json": b"{}"})
    parent = world / "locked"
    parent.mkdir()
    parent.chmod(0o500)
    prefix = ()
    if os.geteuid() == 0:  # root ignores file modes: drop the capabilities that let it
        if not shutil.which("setpriv"):
            pytest.skip("running as root without setpriv: cannot provoke a permission error")
        prefix = ("setpriv", "--bounding-set", "-dac_override,-dac_read_search")
    src = _small_dataset(world / "src")
    try:
        r = mmds_cli("pull", str(world / "store"), str(parent / "out"), prefix=prefix)
        w = mmds_cli("publish", str(src), str(parent / "store"), "--no-validate", prefix=prefix)  # a folder store
    finally:
        parent.chmod(0o700)
    line = one_error_line(r)
    assert r.returncode == 1 and f"cannot write to {parent}" in line and "permission denied" in line, line
    assert "credentials" not in line
    line = one_error_line(w)
    assert w.returncode == 1 and f"cannot write to {parent}" in line and "permission denied" in line, line
    assert "credentials" not in line


# ---- 8. a full disk during pull ------------------------------------------------------------------
def test_pull_onto_a_full_disk(world):
    src = _small_dataset(world / "src")
    for i in range(100):  # 150 KB declared (the free-space check passes), but a 4 KiB page each on the tmpfs
        (src / "data" / f"{i}.bin").write_bytes(os.urandom(1500))
    P.publish(src, str(world / "store"), check=False)
    mnt = world / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        r = mmds_cli("pull", str(world / "store"), str(mnt / "out"))
        line = one_error_line(r)
        assert r.returncode == 1 and f"disk full while writing to {mnt / 'out'}" in line, line
        assert "pull again" in line and not (mnt / "out").exists()
        assert not [p for p in mnt.rglob("*.tmp")]  # no half-written file left behind
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
