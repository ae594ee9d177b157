"""Pull throughput from a folder store: the bounded, hash-while-copying path vs the old copy-then-hash one.

A synthetic dataset (``--mb`` MB of random bytes in ``--files`` files, plus ``meta/info.json``) is
published to a folder store once. Each round then pulls it into fresh folders with both paths,
interleaved (the order alternates), and deletes them:

* new: :func:`mmds.datasets.publish.pull` (each object read once, at most its declared size,
  hashed as it is written, fsynced, renamed; the free-space check and the writer lock included);
* old: the code before issue 22, kept here: ``fs.get_file`` copies each object whole (sendfile),
  fsync, rename, then every file is read again to hash it.

The store's objects are in the page cache for both (no cache dropping: the machine is shared), so
this measures the local work (copy, hash, fsync), not a disk's read speed. Prints each round, the
medians in MB/s and the ratio new / old.

    .venv/bin/python benchmarks/bench_pull.py [--mb 200] [--files 8] [--rounds 5]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
import uuid
from pathlib import Path


def old_pull(url: str, dst: Path) -> None:
    """The pre-issue-22 ``pull`` of a fresh folder (no resume to check): copy whole, then hash all."""
    from mmds.datasets import manifest as mf
    from mmds.datasets import publish as P

    man = P.read_manifest(url)
    fs, root = P.open_store(url)
    part = dst.with_name(dst.name + ".partial")
    folders: set[Path] = set()
    for rel, f in man["files"].items():
        target = part / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f"{target.name}.{uuid.uuid4().hex[:8]}.tmp")
        fs.get_file(P._object(root, f["sha256"]), str(tmp))
        mf.fsync(tmp)
        tmp.replace(target)
        folders.update(p for p in target.parents if p == part or part in p.parents)
    for folder in sorted(folders, key=lambda p: -len(p.parts)):
        mf.fsync(folder, folder=True)
    P._verify(part, man, url, rehash=True)  # the old _verify: every file hashed again
    part.replace(dst)
    mf.fsync(dst.parent, folder=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=int, default=200, help="dataset size in MB (10^6 bytes)")
    ap.add_argument("--files", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--tmp", default="", help="folder for the store and the pulls (default: the system's)")
    args = ap.parse_args()

    from mmds.datasets.publish import publish, pull

    tmp = Path(tempfile.mkdtemp(prefix="bench_pull_", dir=args.tmp or None))
    try:
        src = tmp / "src"
        (src / "meta").mkdir(parents=True)
        (src / "meta" / "info.json").write_text("{}")
        per = args.mb * 10**6 // args.files
        for i in range(args.files):
            (src / "data").mkdir(exist_ok=True)
            (src / "data" / f"file-{i:03d}.bin").write_bytes(os.urandom(per))
        store = str(tmp / "store")
        total = publish(src, store, check=False)["bytes"]
        shutil.rmtree(src)
        times: dict[str, list[float]] = {"old": [], "new": []}
        paths = {"old": old_pull, "new": pull}
        for r in range(args.rounds):
            order = ("old", "new") if r % 2 == 0 else ("new", "old")
            for name in order:
                dst = tmp / f"{name}-{r}"
                t0 = time.perf_counter()
                paths[name](store, dst)
                times[name].append(time.perf_counter() - t0)
                shutil.rmtree(dst)
            print(f"round {r}: " + ", ".join(f"{n} {times[n][-1]:.2f} s" for n in ("old", "new")), flush=True)
        med = {n: statistics.median(t) for n, t in times.items()}
        for n in ("old", "new"):
            print(f"{n}: median {med[n]:.2f} s, {total / med[n] / 1e6:.0f} MB/s ({total / 1e6:.0f} MB, "
                  f"{args.files + 1} files, {args.rounds} rounds)")
        print(f"ratio new / old throughput: {med['old'] / med['new']:.2f}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
