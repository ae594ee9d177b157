"""Peak memory of ``mmds import`` on one long episode of RGB images (issue 22: statistics streamed).

Writes a ROS 2 MCAP bag of ``--frames`` ``rgb8`` images of ``--size`` x ``--size`` pixels at 30 Hz
(a moving gradient, so the encoder has real work), then runs ``python -m mmds import BAG --fps 30
--out DIR`` in a child process and reports its peak resident set size (``ru_maxrss`` from
``os.wait4``, MiB), seconds and the dataset's size. ``--src`` runs another copy of mmds' sources
(e.g. a snapshot of the code before a change) through ``PYTHONPATH``.

    .venv/bin/python benchmarks/bench_import_memory.py [--frames 600] [--size 512] [--src DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

T0 = 1_700_000_000 * 10**9  # ns: the bag's first stamp


def write_bag(path: Path, frames: int, size: int, fps: float = 30.0) -> None:
    """A ROS 2 MCAP bag of ``frames`` rgb8 images (``size`` x ``size``) on /cam/color/image_raw."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from mmds.rosimport.msgtypes import base_typestore

    ts = base_typestore()
    T = ts.types
    yy, xx = np.mgrid[0:size, 0:size]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/cam/color/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        for k in range(frames):
            t = T0 + int(k * 1e9 / fps)
            img = np.stack([(xx + 2 * k) % 256, (yy + k) % 256, (xx + yy) // 4 % 256], -1).astype(np.uint8)
            s, ns = divmod(t, 10**9)
            hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=s, nanosec=ns), frame_id="cam")
            msg = T["sensor_msgs/msg/Image"](header=hdr, height=size, width=size, encoding="rgb8", is_bigendian=0,
                                             step=3 * size, data=img.reshape(-1))
            w.write(conn, t, ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))


def measure(bag: Path, out: Path, src: str | None = None) -> dict:
    """Run ``mmds import`` on ``bag`` in a child process: peak RSS (MiB), seconds, exit status."""
    env = dict(os.environ, COLUMNS="200")
    if src:
        env["PYTHONPATH"] = str(src) + os.pathsep + env.get("PYTHONPATH", "")
    t = time.perf_counter()
    with open(out.parent / "stdout.txt", "w+b") as fo, open(out.parent / "stderr.txt", "w+b") as fe:
        p = subprocess.Popen([sys.executable, "-m", "mmds", "import", str(bag), "--fps", "30", "--out", str(out),
                              "--json"], env=env, stdout=fo, stderr=fe)
        _, status, usage = os.wait4(p.pid, 0)  # this child's own rusage (ru_maxrss: KiB on Linux)
        p.returncode = os.waitstatus_to_exitcode(status)
        fo.seek(0)
        fe.seek(0)
        stdout, stderr = fo.read(), fe.read()
    if p.returncode != 0:
        raise SystemExit(f"import failed ({p.returncode}): {stderr.decode()[-2000:]}")
    frames = json.loads(stdout)["frames"]
    return {"peak_rss_mib": round(usage.ru_maxrss / 1024, 1), "seconds": round(time.perf_counter() - t, 1),
            "frames": frames}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--src", default=None, help="a folder holding the `mmds` package to run instead")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_import_memory_"))
    try:
        write_bag(tmp / "bag", args.frames, args.size)
        r = measure(tmp / "bag", tmp / "ds", args.src)
        print(json.dumps({"frames": args.frames, "size": args.size, "src": args.src or "installed", **r}))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
