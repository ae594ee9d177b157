"""A real two-node Ray cluster that can only ever talk over loopback, for tests and benchmarks.

Outside a network namespace Ray 2.61 binds every interface and uses the machine's own non-loopback
address even with ``--node-ip-address 127.0.0.1`` (and probes a public address to find its IP).
So the cluster lives in a private network namespace: ``unshare -n`` (root) holds one whose only
interface is ``lo`` (brought up here with an ioctl, no ``ip`` needed); the head and a second
node start in it with ``ray start`` on 127.0.0.1, and every command that talks to the cluster is
run in it through ``nsenter``. Token authentication (Ray 2.61's default) uses a token file in the
cluster's own folder (``RAY_AUTH_TOKEN_PATH``), never ``~/.ray``. ``stop`` kills exactly the
processes inside the namespace (not ``ray stop``, which would stop every Ray on the machine).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HEAD_PORT, NODE2_MANAGER_PORT = 6390, 6395
_LO_UP = ("import fcntl, socket, struct; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); "
          "f = struct.unpack('16sH14s', fcntl.ioctl(s, 0x8913, struct.pack('16sH14s', b'lo', 0, b'')))[1]; "
          "fcntl.ioctl(s, 0x8914, struct.pack('16sH14s', b'lo', f | 1, b''))")
_WAIT_NODES = ("import ray, sys, time; ray.init(address=sys.argv[1], log_to_driver=False); t = time.time()\n"
               "while sum(n['Alive'] for n in ray.nodes()) < int(sys.argv[2]) and time.time() - t < 60: "
               "time.sleep(0.2)\nsys.exit(sum(n['Alive'] for n in ray.nodes()) < int(sys.argv[2]))")


def unavailable() -> str:
    """Why a loopback cluster cannot start here ('' when it can)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return "the ray extra is not installed (pip install 'mmds-toolkit[ray]')"
    for tool in ("unshare", "nsenter"):
        if shutil.which(tool) is None:
            return f"{tool} (util-linux) is missing"
    if os.geteuid() != 0:
        return "a private network namespace (unshare -n) needs root"
    r = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"unshare -n fails here: {r.stderr.strip()[:200]}"
    return ""


class LoopbackCluster:
    """``with LoopbackCluster() as c: c.run([...])``: a head (``head_cpus``) and a node (``node_cpus``)."""

    def __init__(self, head_cpus: int = 2, node_cpus: int = 2, object_store_mb: int = 200):
        self.head_cpus, self.node_cpus, self.store = head_cpus, node_cpus, object_store_mb * 2**20
        self.dir = Path(tempfile.mkdtemp(prefix="mray", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
        self.address = f"127.0.0.1:{HEAD_PORT}"
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
        self.env.update(PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
                        RAY_AUTH_TOKEN_PATH=str(self.dir / "token"), RAY_USAGE_STATS_ENABLED="0",
                        MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        (self.dir / "token").write_text(secrets.token_hex(32))
        os.chmod(self.dir / "token", 0o600)
        self.holder: subprocess.Popen | None = None

    # ---- lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> LoopbackCluster:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        self.holder = subprocess.Popen(["unshare", "-n", "--", "sleep", "infinity"], start_new_session=True)
        mine = os.readlink("/proc/self/ns/net")
        t = time.time()
        while os.readlink(f"/proc/{self.holder.pid}/ns/net") == mine:  # unshare has not exec'd sleep yet
            if time.time() - t > 10:
                raise RuntimeError("unshare -n did not create a network namespace")
            time.sleep(0.01)
        self.run([sys.executable, "-c", _LO_UP], check=True)
        common = ["--node-ip-address", "127.0.0.1", "--disable-usage-stats", "--object-store-memory", str(self.store)]
        self.run(["ray", "start", "--head", "--port", str(HEAD_PORT), "--num-cpus", str(self.head_cpus),
                  "--include-dashboard=false", "--temp-dir", str(self.dir / "ray"), *common,
                  '--system-config={"health_check_period_ms":1000,"health_check_failure_threshold":3}'],
                 check=True, timeout=120)
        self.start_node2()

    def start_node2(self) -> None:
        self.run(["ray", "start", "--address", self.address, "--num-cpus", str(self.node_cpus),
                  "--node-manager-port", str(NODE2_MANAGER_PORT), "--node-ip-address", "127.0.0.1",
                  "--disable-usage-stats", "--object-store-memory", str(self.store)], check=True, timeout=120)
        self.run([sys.executable, "-c", _WAIT_NODES, self.address, "2"], check=True, timeout=90)

    def stop(self) -> None:
        if self.holder is None:
            return shutil.rmtree(self.dir, ignore_errors=True)
        for sig in (signal.SIGTERM, signal.SIGKILL):
            pids = self._pids()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, sig)
            t = time.time()
            while self._pids() and time.time() - t < 10:
                time.sleep(0.1)
        if self.holder is not None:
            self.holder.kill()
            self.holder.wait()
        shutil.rmtree(self.dir, ignore_errors=True)

    def _pids(self, *also: str) -> list[int]:
        """Processes inside the namespace (but its holder) whose command line holds every string in ``also``."""
        try:
            ns = os.readlink(f"/proc/{self.holder.pid}/ns/net")
        except OSError:
            return []
        out = []
        for p in Path("/proc").iterdir():
            if not p.name.isdigit() or int(p.name) == self.holder.pid:
                continue
            try:
                if os.readlink(p / "ns" / "net") != ns:
                    continue
                cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if all(a in cmd for a in also):
                out.append(int(p.name))
        return out

    def kill_node2(self) -> int:
        """SIGKILL the second node's raylet (its workers die with it); returns how many processes."""
        pids = self._pids("raylet", f"node_manager_port={NODE2_MANAGER_PORT}")
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
        return len(pids)

    # ---- commands in the namespace -----------------------------------------------------------------
    def _argv(self, args: list[str]) -> list[str]:
        return ["nsenter", "-t", str(self.holder.pid), "-n", "--", *args]

    def run(self, args: list[str], check: bool = False, timeout: float = 600, **kw) -> subprocess.CompletedProcess:
        r = subprocess.run(self._argv(args), env=self.env, capture_output=True, text=True, timeout=timeout, **kw)
        if check and r.returncode != 0:
            raise RuntimeError(f"{' '.join(args[:3])} failed ({r.returncode}): {(r.stderr or r.stdout)[-1500:]}")
        return r

    def popen(self, args: list[str], **kw) -> subprocess.Popen:
        return subprocess.Popen(self._argv(args), env=self.env, **kw)

    def mmds(self, *args: str, **kw) -> subprocess.CompletedProcess:
        return self.run([sys.executable, "-m", "mmds", *args], **kw)
