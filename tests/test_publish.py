"""Publish / pull against a real S3-protocol server (moto's, on 127.0.0.1) and a local folder."""

import json
import os
import socket
import subprocess
import sys

import pytest

from mmds.datasets.manifest import MANIFEST, build_manifest
from mmds.datasets.publish import publish, pull
from mmds.datasets.validate import validate
from mmds.errors import MmdsError
from mmds.record import CollectConfig, collect


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A moto S3 server on a free loopback port, with test credentials in the environment."""
    import boto3
    from moto.server import ThreadedMotoServer

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    env = {"AWS_ACCESS_KEY_ID": "testing-key", "AWS_SECRET_ACCESS_KEY": "secret-do-not-print",
           "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
           "AWS_EC2_METADATA_DISABLED": "true"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    client = boto3.client("s3")
    client.create_bucket(Bucket="mmds")
    yield client
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    server.stop()


def _dataset(root, seed=0):
    collect(CollectConfig(out=str(root), episodes=2, max_steps=5, size=32, modalities=("rgb", "depth", "state"),
                          seed=seed))
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return _dataset(tmp_path_factory.mktemp("pub") / "ds")


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.relative_to(root).parts[0] != ".mmds"}


def mmds_cli(*args):
    return subprocess.run([sys.executable, "-m", "mmds", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("backend", ["s3", "folder"])
def test_round_trip_and_incremental_publish(backend, data, s3, tmp_path):
    url = "s3://mmds/rt" if backend == "s3" else str(tmp_path / "store")
    first = publish(data, url)
    assert first["uploaded_files"] == first["files"] == len(_files(data))
    again = publish(data, url, check=False)
    assert again["uploaded_files"] == 0 and again["fingerprint"] == first["fingerprint"]
    r = mmds_cli("pull", url, str(tmp_path / "copy"))
    assert r.returncode == 0, r.stderr
    assert "all verified" in r.stdout
    assert _files(tmp_path / "copy") == _files(data)
    assert validate(tmp_path / "copy").ok
    (data / "NOTES.md").write_text("one more file")
    try:
        changed = publish(data, url, check=False)
        assert changed["uploaded_files"] == 1 and changed["uploaded_bytes"] == len("one more file")
    finally:
        (data / "NOTES.md").unlink()


def test_interrupted_publish_reads_as_absent_and_resumes(data, s3, tmp_path):
    man = build_manifest(data)
    publish(data, "s3://mmds/int", check=False)
    # what an interrupted publish leaves: some objects, no manifest
    s3.delete_object(Bucket="mmds", Key=f"int/{MANIFEST}")
    shas = sorted({f["sha256"] for f in man["files"].values()})
    for sha in shas[:3]:
        s3.delete_object(Bucket="mmds", Key=f"int/objects/{sha[:2]}/{sha}")
    with pytest.raises(MmdsError, match="holds no mmds-manifest.json"):
        pull("s3://mmds/int", tmp_path / "early")
    assert not (tmp_path / "early").exists()
    resumed = publish(data, "s3://mmds/int", check=False)
    assert resumed["uploaded_files"] == 3
    pull("s3://mmds/int", tmp_path / "late")
    assert _files(tmp_path / "late") == _files(data)


def test_concurrent_publishers_never_mix(data, s3, tmp_path):
    other = _dataset(tmp_path / "other", seed=7)
    procs = [subprocess.Popen([sys.executable, "-m", "mmds", "publish", str(d), "s3://mmds/race", "--no-validate"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for d in (data, other)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    pull("s3://mmds/race", tmp_path / "winner")
    got = _files(tmp_path / "winner")
    assert got in (_files(data), _files(other))  # one whole dataset, never a mixture


def test_tampered_object_is_refused(data, s3, tmp_path):
    publish(data, "s3://mmds/tamper", check=False)
    man = json.loads(s3.get_object(Bucket="mmds", Key=f"tamper/{MANIFEST}")["Body"].read())
    rel, f = next((k, v) for k, v in man["files"].items() if k.startswith("data/"))
    key = f"tamper/objects/{f['sha256'][:2]}/{f['sha256']}"
    body = bytearray(s3.get_object(Bucket="mmds", Key=key)["Body"].read())
    body[len(body) // 2] ^= 0xFF
    s3.put_object(Bucket="mmds", Key=key, Body=bytes(body))
    r = mmds_cli("pull", "s3://mmds/tamper", str(tmp_path / "bad"))
    assert r.returncode == 1 and f"{rel} does not match the manifest" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "bad").exists() and not (tmp_path / "bad.partial" / rel).exists()


def test_errors_are_one_line_without_secrets(data, s3, tmp_path, monkeypatch):
    bad = tmp_path / "broken"
    _dataset(bad)
    next((bad / "videos").rglob("*.mp4")).unlink()
    r = mmds_cli("publish", str(bad), "s3://no-such-bucket/broken")  # validation comes first
    assert r.returncode == 1 and "does not validate" in r.stderr and "mmds validate" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    cases = [("nosuch://x/y", "unsupported URL scheme 'nosuch'"), ("s3://no-such-bucket/x", "bucket does not exist"),
             ("hf://models/x", "expected hf://datasets/<owner>/<name>")]
    for url, msg in cases:
        with pytest.raises(MmdsError, match=msg) as err:
            publish(data, url, check=False)
        assert "secret-do-not-print" not in str(err.value)
    with pytest.raises(MmdsError, match="holds no mmds-manifest.json"):
        pull("s3://mmds/never-published", tmp_path / "x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep").write_text("x")
    with pytest.raises(MmdsError, match="is not empty"):
        pull("s3://mmds/rt", tmp_path / "full")
    for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
        monkeypatch.delenv(k)
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
    with pytest.raises(MmdsError, match="no S3 credentials found"):
        publish(data, "s3://mmds/nocreds", check=False)
    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    with pytest.raises(MmdsError, match="no Hugging Face token"):
        publish(data, "hf://datasets/someone/cartpole", check=False)
