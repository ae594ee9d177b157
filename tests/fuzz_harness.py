"""The fuzzing harness behind tests/test_fuzz.py (issue 22): run an ``mmds`` command in this process
on a generated input and check the outcome every reader of untrusted bytes owes its user.

For every input: exit 0, or exactly one ``error:`` line with exit 1 or 2 (``validate``: or its
listing of problems ending ``invalid:``, exit 1); no traceback and no
"unexpected ... please report it"; the process's resident memory stays within ``RSS_BOUND`` of what
it was before the command (sampled every 5 ms by a watcher thread: an address-space limit breaks
torch and pyarrow, see issue 22); no file grows beyond ``FSIZE_BOUND`` (RLIMIT_FSIZE, with SIGXFSZ
ignored so the write fails instead of killing the run); and nothing outside the command's own output
and temporary folders changes (the input, and a victim folder beside it, are compared before/after).

Modes: the normal suite runs ``SHORT_EXAMPLES`` inputs per target with derandomised seeds (the same
inputs on every run). ``MMDS_FUZZ_SECONDS=S`` runs each target for about S seconds with fresh seeds,
and ``MMDS_FUZZ_REPORT=FILE`` writes how many inputs each target ran and how they ended (JSON).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import resource
import signal
import sys
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

FUZZ_SECONDS = float(os.environ.get("MMDS_FUZZ_SECONDS", "0") or 0)  # 0: the short, deterministic mode
SHORT_EXAMPLES = int(os.environ.get("MMDS_FUZZ_EXAMPLES", "15"))
RSS_BOUND = int(os.environ.get("MMDS_FUZZ_RSS_MIB", "1024")) << 20  # bytes above the resident set before
FSIZE_BOUND = 256 << 20  # bytes: the largest file any fuzzed command may write
STATS: dict[str, Counter] = defaultdict(Counter)  # target -> outcome counts (the long mode's report)


@dataclass
class Outcome:
    code: int
    stderr: str
    stdout: str
    rss_growth: int  # bytes: peak resident set during the command minus the resident set before it
    seconds: float


def _rss() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@contextlib.contextmanager
def _bounded_files():
    old = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (FSIZE_BOUND, old[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old)
        signal.signal(signal.SIGXFSZ, handler)


def run_cli(args: list[str], cwd: Path, tmp: Path) -> Outcome:
    """``mmds ARGS`` in this process (as the console script runs it), cwd ``cwd``, TMPDIR ``tmp``."""
    from mmds.cli import main

    err, std, peak, stop = io.StringIO(), io.StringIO(), [0], threading.Event()
    base = _rss()

    def watch():
        while not stop.wait(0.005):
            peak[0] = max(peak[0], _rss())

    watcher = threading.Thread(target=watch, daemon=True)
    argv, here, env_tmp = sys.argv, os.getcwd(), os.environ.get("TMPDIR")
    sys.argv, code, t0 = ["mmds", *map(str, args)], 0, time.perf_counter()
    os.chdir(cwd)
    os.environ["TMPDIR"] = str(tmp)
    watcher.start()
    try:
        with _bounded_files(), contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
            main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        stop.set()
        watcher.join()
        sys.argv = argv
        os.chdir(here)
        if env_tmp is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = env_tmp
    return Outcome(code, err.getvalue(), std.getvalue(), max(peak[0], _rss()) - base, time.perf_counter() - t0)


def check(target: str, o: Outcome, args: list, root: Path | None = None) -> None:
    """The property every input must satisfy (see the module docstring); counts the outcome (the
    error's first words, ``root`` written as WORK) in :data:`STATS`."""
    lines = [s for s in o.stderr.splitlines() if s.strip()]
    errors = [s for s in lines if s.startswith("error:")]
    STATS[target][f"exit {o.code}"] += 1
    if errors:
        first = errors[0].replace(str(root), "WORK") if root else errors[0]
        STATS[target][" ".join(first.split()[1:5])[:80]] += 1
    where = f"mmds {' '.join(map(str, args))}: exit {o.code}\n{o.stderr[-3000:]}"
    assert o.code in (0, 1, 2), where
    assert "Traceback" not in o.stderr and "unexpected" not in o.stderr, where
    report = args[0] == "validate" and o.code == 1 and "invalid:" in o.stdout  # validate's listing, on stdout
    if report:
        STATS[target]["validate: invalid"] += 1
    assert (len(errors) == 1 or report and not errors) if o.code else not errors, where
    assert o.rss_growth < RSS_BOUND, f"{where}\nresident memory grew {o.rss_growth / 2**20:.0f} MiB"


def tree(root: Path, skip: tuple[str, ...] = ()) -> dict[str, tuple[int, int]]:
    """Every file under ``root`` (not under ``skip`` sub-folders): relative path -> (size, mtime ns)."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_symlink() or not p.is_file() or any(rel == s or rel.startswith(s + "/") for s in skip):
            continue
        st_ = p.stat()
        out[rel] = (st_.st_size, st_.st_mtime_ns)
    return out


class Workspace:
    """``work/in`` (the input), ``work/out`` (the command's output), ``work/tmp`` (its TMPDIR) and
    ``work/victim`` (files nothing may touch); :meth:`run` checks everything but ``out`` and ``tmp``."""

    def __init__(self, root: Path):
        import shutil

        shutil.rmtree(root, ignore_errors=True)
        self.root, self.inp, self.out, self.tmp = root, root / "in", root / "out", root / "tmp"
        for d in (self.inp, self.tmp, root / "victim"):
            d.mkdir(parents=True)
        (root / "victim" / "keep.txt").write_text("mine")

    def run(self, target: str, args: list, may_change: tuple[str, ...] = ()) -> Outcome:
        """Run ``mmds ARGS`` and check it; ``may_change``: input sub-paths the command may write
        (a dataset's own ``.mmds`` state)."""
        import shutil

        shutil.rmtree(self.out, ignore_errors=True)
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.tmp.mkdir()
        skip = ("out", "tmp", *(f"in/{m}" for m in may_change))
        before = tree(self.root, skip)
        o = run_cli(list(args), self.root, self.tmp)
        check(target, o, args, self.root)
        assert tree(self.root, skip) == before, f"mmds {args}: changed files outside its output folder"
        return o


# ---- generated inputs ---------------------------------------------------------------------------
EDGE_INTS = [0, 1, -1, 2**31 - 1, 2**31, 2**32 - 1, 2**53, 2**63 - 1, -(2**63), 10**12]
EDGE_TEXT = ["", "../../victim/keep.txt", "/etc/passwd", "..", "a/../../b", "%s%n{0}", "\x00", "é" * 3,
             "{episode_chunk:03d}/../../x", "NaN", "1e400", "-1", "rgb", "events"]
scalars = st.one_of(st.none(), st.booleans(), st.sampled_from(EDGE_INTS), st.integers(),
                    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(EDGE_TEXT),
                    st.text(max_size=12))
#: JSON/YAML values: hostile scalars, nested a few levels (wide lists included)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                       st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                      max_leaves=12)


@st.composite
def mutated_json(draw, doc):
    """``doc`` with a few of its values replaced, deleted, or retyped (paths into its structure)."""
    import copy

    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 3))):
        node, key = _pick(draw, doc)
        if node is None:
            return draw(values)  # the whole document replaced
        how = draw(st.sampled_from(["replace", "replace", "delete", "wrap"]))
        if how == "delete" and isinstance(node, dict):
            node.pop(key, None)
        elif how == "wrap":
            node[key] = [node[key]]
        else:
            node[key] = draw(values)
    return doc


def _pick(draw, doc):
    """A (container, key) somewhere in ``doc``, or (None, None) for the document itself."""
    node, key, path = None, None, doc
    for _ in range(draw(st.integers(0, 4))):
        if isinstance(path, dict) and path:
            k = draw(st.sampled_from(sorted(path, key=str)))
        elif isinstance(path, list) and path:
            k = draw(st.integers(0, len(path) - 1))
        else:
            break
        node, key, path = path, k, path[k]
    return node, key


@st.composite
def mutated_bytes(draw, data: bytes, hot: int = 4096, keep: int = 0):
    """``data`` with a few edits: bytes overwritten, a 4/8-byte little-endian field set to an edge
    value (the lengths and counts of binary formats), a run zeroed or 0xFF-ed, a cut or an insert.
    Two thirds of the edits land in the first / last ``hot`` bytes (headers and summaries); the first
    ``keep`` bytes (a format's magic) stay, so the input reaches the reader's parser."""
    buf = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        n = len(buf)
        if n <= keep:
            break
        where = draw(st.sampled_from(["head", "tail", "any"]))
        lo, hi = {"head": (keep, min(n, keep + hot)), "tail": (max(keep, n - hot), n), "any": (keep, n)}[where]
        at = draw(st.integers(lo, max(lo, hi - 1)))
        op = draw(st.sampled_from(["byte", "field4", "field8", "run", "cut", "insert"]))
        if op == "byte":
            buf[at] = draw(st.integers(0, 255))
        elif op in ("field4", "field8"):
            width = 4 if op == "field4" else 8
            v = draw(st.sampled_from(EDGE_INTS)) % (1 << (8 * width))
            buf[at:at + width] = v.to_bytes(width, "little")
        elif op == "run":
            k = draw(st.integers(1, 64))
            buf[at:at + k] = bytes([draw(st.sampled_from([0, 0xFF]))]) * len(buf[at:at + k])
        elif op == "cut":
            del buf[at:]
        else:
            buf[at:at] = draw(st.binary(min_size=1, max_size=16))
    return bytes(buf)


def fuzz(target: str, strategy, body, examples: int = SHORT_EXAMPLES) -> int:
    """Run ``body(value)`` on inputs drawn from ``strategy``: ``examples`` derandomised ones, or with
    MMDS_FUZZ_SECONDS fresh seeds until the time is up. Returns how many inputs ran."""
    ran = [0]

    def counted():  # a fresh function for each decoration (hypothesis decorates a function once)
        def run(v):
            ran[0] += 1
            body(v)
        return run

    common = dict(deadline=None, database=None, suppress_health_check=list(HealthCheck), print_blob=True)
    if not FUZZ_SECONDS:
        given(strategy)(settings(max_examples=examples, derandomize=True, **common)(counted()))()
    else:
        t_end, k = time.monotonic() + FUZZ_SECONDS, int(time.time())
        while time.monotonic() < t_end:
            given(strategy)(settings(max_examples=25, **common)(seed(k)(counted())))()
            k += 1
    STATS[target]["inputs"] += ran[0]
    _report()
    return ran[0]


def _report() -> None:
    path = os.environ.get("MMDS_FUZZ_REPORT")
    if path:
        Path(path).write_text(json.dumps({t: dict(c) for t, c in STATS.items()}, indent=2, sort_keys=True))
