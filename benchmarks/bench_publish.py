"""Publish throughput to a loopback S3 server: `mmds publish` vs a plain recursive ``fs.put``.

Both send the same dataset folder (recorded first with ``mmds collect``: cartpole-swingup RGB +
depth + events + state, LeRobot v3 + MCAP + event sidecar) to moto's S3 server on 127.0.0.1 through
s3fs, each round to fresh prefixes, interleaved. mmds' time includes hashing every file (its hash
cache is cleared each round), the listing of existing objects and the manifest; validation is
timed separately (it reads the dataset once, not the network). Prints MB/s and the ratio.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_publish.py [--episodes 20] [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--max-steps", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--data", default="", help="an existing dataset (default: record one)")
    args = ap.parse_args()

    import logging

    import boto3
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    os.environ.update(AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench", AWS_DEFAULT_REGION="us-east-1",
                      AWS_ENDPOINT_URL=f"http://127.0.0.1:{port}")
    boto3.client("s3").create_bucket(Bucket="bench")

    from mmds.datasets.publish import open_store, publish
    from mmds.datasets.validate import validate
    from mmds.record import CollectConfig, collect

    tmp = Path(tempfile.mkdtemp(prefix="bench_publish_"))
    try:
        root = Path(args.data) if args.data else tmp / "ds"
        if not args.data:
            collect(CollectConfig(out=str(root), episodes=args.episodes, max_steps=args.max_steps,
                                  modalities=("rgb", "depth", "events", "state"), format=("lerobot", "mcap")))
        files = [p for p in root.rglob("*") if p.is_file() and p.relative_to(root).parts[0] != ".mmds"]
        mb = sum(p.stat().st_size for p in files) / 1e6
        t = time.perf_counter()
        validate(root)
        val_s = time.perf_counter() - t
        print(f"# dataset: {len(files)} files, {mb:.1f} MB; moto S3 on 127.0.0.1 via s3fs; "
              f"{os.cpu_count()} CPUs; validation alone {val_s:.1f} s")
        ours, plain, ratios = [], [], []
        staging = tmp / "plain"  # the same files without the local state folder
        shutil.copytree(root, staging, ignore=shutil.ignore_patterns(".mmds"))
        open_store("s3://bench")[0].ls("bench")  # both paths then share one warm s3fs client
        for r in range(args.rounds):
            (root / ".mmds" / "hashes.json").unlink(missing_ok=True)
            t = time.perf_counter()
            s = publish(root, f"s3://bench/mmds-{r}", check=False)
            a = time.perf_counter() - t
            assert s["uploaded_files"] == len(files), s
            fs, _ = open_store(f"s3://bench/plain-{r}")
            t = time.perf_counter()
            fs.put(str(staging), f"bench/plain-{r}", recursive=True)
            b = time.perf_counter() - t
            ours.append(mb / a)
            plain.append(mb / b)
            ratios.append(b / a)
            print(f"round {r}: mmds publish {mb / a:6.1f} MB/s, fs.put {mb / b:6.1f} MB/s -> {b / a:.2f}x", flush=True)
        print(f"median: mmds {statistics.median(ours):.1f} MB/s, fs.put {statistics.median(plain):.1f} MB/s: "
              f"{statistics.median(ours) / statistics.median(plain):.2f}x (paired {statistics.median(ratios):.2f}x; "
              "goal >= 0.8x)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        server.stop()


if __name__ == "__main__":
    main()
