"""A store whose objects or manifest disagree with what they declare: ``mmds pull`` reads each object
only up to its declared size (hashing while it copies), bounds the manifest in bytes and entries,
checks the free space first, and leaves the output folder complete or absent."""

import hashlib
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from mmds.datasets import manifest as mf
from mmds.datasets import publish as P
from mmds.datasets.manifest import MANIFEST
from mmds.errors import MmdsError, MmdsRuntimeError
from test_publish import s3  # noqa: F401 - the moto S3 server fixture
from test_publish_hostile import folder_store, manifest, one_error_line

BIG = 1 << 16  # bytes the manifest declares for data/big.bin
CAP = 100_000  # entries per manifest, as documented


@pytest.fixture
def world(tmp_path: Path) -> Path:
    """The test's folder: ``store`` (the hostile store) and ``out`` (the pull target) go in it."""
    return tmp_path


def pull_cli(store: str, out: Path, fsize: int | None = None) -> subprocess.CompletedProcess:
    """``mmds pull`` in a child; ``fsize``: RLIMIT_FSIZE, so no file it writes can grow past that many bytes."""
    def limit() -> None:
        if fsize is not None:  # Python ignores SIGXFSZ: a longer write fails with EFBIG
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    return subprocess.run([sys.executable, "-m", "mmds", "pull", store, str(out)], capture_output=True, text=True,
                          timeout=120, env=dict(os.environ, AWS_MAX_ATTEMPTS="1"), preexec_fn=limit)


def bytes_read() -> int:
    """Bytes this process has read through read() / pread() / sendfile (``rchar`` of /proc/self/io)."""
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("rchar:"):
            return int(line.split()[1])
    raise AssertionError("no rchar in /proc/self/io")


def _store(world: Path) -> dict[str, bytes]:
    files = {"meta/info.json": b"{}", "data/a.bin": os.urandom(4096), "data/big.bin": os.urandom(BIG)}
    folder_store(world / "store", files)
    return files


def _object(world: Path, body: bytes) -> Path:
    sha = hashlib.sha256(body).hexdigest()
    return world / "store" / "objects" / sha[:2] / sha


def assert_complete_or_absent(world: Path, out: Path, files: dict[str, bytes]) -> None:
    """``out`` absent, no temporary file anywhere, and ``out.partial`` (kept to resume) only verified files."""
    assert not out.exists()
    assert not [p for p in world.rglob("*.tmp*")]
    part = out.with_name(out.name + ".partial")
    kept = {p.relative_to(part).as_posix(): p.read_bytes() for p in part.rglob("*") if p.is_file()} \
        if part.exists() else {}
    assert all(files[k] == v for k, v in kept.items()), sorted(kept)


def test_oversize_object_stops_at_the_declared_size(world):
    """The object of data/big.bin grew to 200 MB (sparse, its first 64 KiB the published bytes, so
    a hash of the declared prefix would match): refused at byte 64 KiB + 1; the child may write no
    file past 2 MiB, so a whole copy would fail with EFBIG instead."""
    files = _store(world)
    obj = _object(world, files["data/big.bin"])
    with open(obj, "r+b") as fh:
        fh.truncate(200 << 20)
    out = world / "out"
    r = pull_cli(str(world / "store"), out, fsize=2 << 20)
    line = one_error_line(r)
    assert r.returncode == 1, r.stderr
    assert f"data/big.bin does not match the manifest: its object objects/{obj.parent.name}/{obj.name}" in line, line
    assert f"is larger than the {BIG} bytes the manifest lists" in line and "publish again" in line, line
    assert_complete_or_absent(world, out, files)
    with open(obj, "r+b") as fh:  # the store fixed: the next pull resumes and completes
        fh.truncate(BIG)
    P.pull(str(world / "store"), out)
    assert {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*") if p.is_file()} == files


def test_endless_object_reads_stop_at_the_declared_size(world):
    """An object that never ends (a link to /dev/zero in a folder store): this process reads at most
    the declared sizes (plus 2 MiB of slack), and writes nothing past the limit (RLIMIT_FSIZE)."""
    files = _store(world)
    obj = _object(world, files["data/big.bin"])
    obj.unlink()
    os.symlink("/dev/zero", obj)
    old = resource.getrlimit(resource.RLIMIT_FSIZE)
    before = bytes_read()
    resource.setrlimit(resource.RLIMIT_FSIZE, (32 << 20, old[1]))  # a whole copy stops here (EFBIG), not at the disk
    try:
        with pytest.raises(MmdsRuntimeError, match=f"data/big.bin does not match .* is larger than the {BIG} bytes"):
            P.pull(str(world / "store"), world / "out")
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old)
    read = bytes_read() - before
    assert read <= sum(map(len, files.values())) + (2 << 20), read
    assert_complete_or_absent(world, world / "out", files)


def test_oversize_object_on_s3_is_refused(s3, world):  # noqa: F811
    """The same on the loopback S3 server: the object replaced by its bytes plus 4 MiB (the store
    is written with boto3: an in-process s3fs would stay cached with this server's address)."""
    body = os.urandom(BIG)
    sha = hashlib.sha256(body).hexdigest()
    s3.put_object(Bucket="mmds", Key=f"oversize/objects/{sha[:2]}/{sha}", Body=body + bytes(4 << 20))
    man = manifest({"big.bin": {"size": BIG, "sha256": sha}})
    s3.put_object(Bucket="mmds", Key=f"oversize/{MANIFEST}", Body=json.dumps(man).encode())
    out = world / "out"
    r = pull_cli("s3://mmds/oversize", out)
    line = one_error_line(r)
    assert r.returncode == 1, r.stderr
    assert f"big.bin does not match the manifest: its object objects/{sha[:2]}/{sha} is larger" in line, line
    assert_complete_or_absent(world, out, {"big.bin": body})


def test_local_write_error_is_not_a_store_error(world):
    """A file of the download folder cannot grow (RLIMIT_FSIZE below a listed file's size): the
    message names the local file, not the store."""
    _store(world)
    out = world / "out"
    r = pull_cli(str(world / "store"), out, fsize=BIG // 2)
    line = one_error_line(r)
    assert r.returncode == 1 and f"cannot write to {out}.partial/data/big.bin" in line, line
    assert "File too large" in line and "pull again" in line
    assert "storage unreachable" not in line and str(world / "store") not in line
    assert not out.exists() and not [p for p in world.rglob("*.tmp*")]


def test_too_many_entries_are_refused_before_any_download(world):
    """MAX_FILES + 1 entries (all naming one missing object): one error naming the count and the
    cap, nothing created."""
    entries = {f"d/{i:06d}": {"size": 0, "sha256": "0" * 64} for i in range(CAP + 1)}
    store = world / "store"
    store.mkdir()
    (store / MANIFEST).write_text(json.dumps(manifest(entries)))
    out = world / "out"
    r = pull_cli(str(store), out)
    line = one_error_line(r)
    assert r.returncode == 1 and f"lists {CAP + 1} files, more than the {CAP}" in line, line
    assert "split" in line and MANIFEST in line
    assert not out.exists() and not out.with_name("out.partial").exists()
    assert mf.MAX_FILES == CAP  # the figure docs/datasets.md gives


def test_publish_refuses_more_files_than_pull_takes(world, monkeypatch):
    """The publisher hears of the cap first (here lowered to 2 files)."""
    src = world / "src"
    (src / "meta").mkdir(parents=True)
    for name in ("meta/info.json", "a", "b"):
        (src / name).write_text("{}")
    monkeypatch.setattr(mf, "MAX_FILES", 2)
    with pytest.raises(MmdsError, match="has 3 files, more than the 2 `mmds pull` takes: split it"):
        P.publish(src, str(world / "store"), check=False)
    assert not (world / "store" / MANIFEST).exists()


def test_declared_sizes_beyond_the_free_disk_are_refused_before_copying(world):
    """Entries of 1 TiB each adding up to more than the disk has free: refused before the first byte."""
    free = os.statvfs(world).f_bavail * os.statvfs(world).f_frsize
    n = free // mf.MAX_FILE_BYTES + 2
    entries = {f"data/{i}.bin": {"size": mf.MAX_FILE_BYTES, "sha256": f"{i:064x}"} for i in range(n)}
    store = world / "store"
    store.mkdir()
    (store / MANIFEST).write_text(json.dumps(manifest(entries)))
    out = world / "out"
    r = pull_cli(str(store), out)
    line = one_error_line(r)
    assert r.returncode == 1 and f"cannot pull into {out}: the dataset needs {n * 1024:.1f} GiB more" in line, line
    assert "free some space" in line
    assert not out.exists() and not out.with_name("out.partial").exists()


def test_manifest_is_read_with_a_byte_bound(world):
    """A 200 MB manifest (sparse): refused after reading MAX_MANIFEST_BYTES + 1, never parsed."""
    store = world / "store"
    store.mkdir()
    with open(store / MANIFEST, "wb") as fh:
        fh.truncate(200 << 20)
    before = bytes_read()
    with pytest.raises(MmdsRuntimeError, match=f"larger than {mf.MAX_MANIFEST_BYTES >> 20} MiB"):
        P.pull(str(store), world / "out")
    assert bytes_read() - before <= mf.MAX_MANIFEST_BYTES + (1 << 20)
    assert not (world / "out").exists() and not (world / "out.partial").exists()

