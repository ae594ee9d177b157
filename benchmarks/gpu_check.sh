#!/usr/bin/env bash
# One-shot GPU check: on a machine with one NVIDIA GPU and this repository, set up, run the
# correctness tests that need CUDA (tests/test_cuda.py) and every benchmark that has a GPU meaning
# at GPU sizes, and write OUT/summary.json + OUT/summary.md, all within --budget seconds of wall
# time. Never fatal: a failing step is recorded (failed / timeout) and the next one runs; a step
# whose precondition is missing (no nvidia-smi, no CUDA torch, no Python with mmds, no ray, budget
# left too small) is skipped with the reason. Steps run in order of value, so a budget cut loses
# the least. Each step's output goes to OUT/<step>.log.
#
#   bash benchmarks/gpu_check.sh [--dry-run] [--out DIR] [--budget SECONDS] [--wheels DIR]
#
#   --dry-run   print every step (command, timeout) and run nothing that needs CUDA: only the
#               setup probe (which Python, torch / CUDA, modules present); every other step is
#               reported skipped with the reason; the summary is still written
#   --out DIR   default gpu-check-<date>
#   --budget S  total wall seconds (default 540)
#   --wheels D  wheels to install offline (pip --no-index --target) when mmds' dependencies are
#               missing, e.g. on a machine whose python3 has torch but not mujoco / dm_control
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.." || exit 2
ROOT=$PWD

DRY=0
OUTDIR="gpu-check-$(date +%Y%m%d-%H%M%S)"
BUDGET=540
WHEELS=""
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) DRY=1 ;;
    --out) OUTDIR=${2:?--out needs a folder}; shift ;;
    --budget) BUDGET=${2:?--budget needs seconds}; shift ;;
    --wheels) WHEELS=${2:?--wheels needs a folder}; shift ;;
    -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
    *) echo "gpu_check: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done
case "$BUDGET" in ''|*[!0-9]*) echo "gpu_check: --budget must be whole seconds" >&2; exit 2 ;; esac

mkdir -p "$OUTDIR" || exit 2
OUTDIR=$(cd "$OUTDIR" && pwd)
STEPS="$OUTDIR/steps.tsv"
: > "$STEPS"
HELP="$OUTDIR/_py"
mkdir -p "$HELP"
START=$SECONDS
RESERVE=15  # seconds kept for the summary
export MUJOCO_GL=egl PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=${PYTHONDONTWRITEBYTECODE:-}
[ -n "$PYTHONDONTWRITEBYTECODE" ] || unset PYTHONDONTWRITEBYTECODE

# ---- helpers written next to the results (stdlib + whatever the chosen Python has) --------------
cat > "$HELP/probe.py" <<'EOF'
"""Which Python this is, its torch and CUDA, and which of mmds' modules it can import (one JSON line)."""
import importlib.util, json, sys
mods = ["mmds", "pytest", "mujoco", "dm_control", "OpenGL", "lerobot", "ray", "stable_baselines3"]
out = {"python": sys.executable, "version": sys.version.split()[0],
       "modules": {m: importlib.util.find_spec(m) is not None for m in mods}}
try:
    import torch
    out |= {"torch": torch.__version__, "torch_cuda_build": torch.version.cuda, "cuda": torch.cuda.is_available(),
            "cuda_devices": torch.cuda.device_count()}
except Exception as exc:  # noqa: BLE001 - a broken torch is a finding, not a crash
    out |= {"torch": None, "cuda": False, "torch_error": f"{type(exc).__name__}: {exc}"[:300]}
print(json.dumps(out))
EOF
cat > "$HELP/facts_torch.py" <<'EOF'
"""torch's view of the GPU: name, capability, memory, bf16, cuDNN, fused Adam, SDPA backends."""
import json, torch
d = torch.cuda.current_device()
p = torch.cuda.get_device_properties(d)
w = torch.nn.Parameter(torch.zeros(4, device="cuda"))
try:
    torch.optim.Adam([w], fused=True)
    fused = True
except (RuntimeError, TypeError) as exc:
    fused = f"no: {exc}"[:200]
b = torch.backends.cuda
print(json.dumps({"device": torch.cuda.get_device_name(d), "capability": list(torch.cuda.get_device_capability(d)),
                  "multiprocessors": p.multi_processor_count, "memory_gib": round(p.total_memory / 2**30, 1),
                  "torch": torch.__version__, "cuda": torch.version.cuda, "cudnn": torch.backends.cudnn.version(),
                  "bf16": torch.cuda.is_bf16_supported(), "fused_adam": fused,
                  "sdpa": {"flash": b.flash_sdp_enabled(), "mem_efficient": b.mem_efficient_sdp_enabled(),
                           "cudnn": b.cudnn_sdp_enabled(), "math": b.math_sdp_enabled()}}))
EOF
cat > "$HELP/facts_egl.py" <<'EOF'
"""Which OpenGL device MuJoCo's EGL context lands on, by default and per EGL device index.

Prints one JSON line; writes the first index whose renderer is not a software one to argv[1]."""
import json, os, subprocess, sys
ONE = ("import json, os; os.environ['MUJOCO_GL'] = 'egl'\n"
       "from dm_control import suite\nfrom OpenGL import GL\n"
       "from dm_control._render.pyopengl import egl_ext\n"
       "p = suite.load('cartpole', 'swingup').physics\nimg = p.render(84, 84, camera_id=0)\n"
       "with p.contexts.gl.make_current() as c:\n"
       "    s = [c.call(GL.glGetString, x).decode() for x in (GL.GL_VENDOR, GL.GL_RENDERER, GL.GL_VERSION)]\n"
       "print(json.dumps({'vendor': s[0], 'renderer': s[1], 'version': s[2], 'devices': len(egl_ext.eglQueryDevicesEXT()),"
       " 'frame_mean': float(img.mean())}))")
SOFT = ("llvmpipe", "softpipe", "swrast", "software")


def probe(index):
    env = dict(os.environ, MUJOCO_GL="egl")
    env.pop("MUJOCO_EGL_DEVICE_ID", None)
    if index is not None:
        env["MUJOCO_EGL_DEVICE_ID"] = str(index)
    r = subprocess.run([sys.executable, "-c", ONE], env=env, capture_output=True, text=True, timeout=60)
    if r.returncode:
        return {"error": (r.stderr.strip().splitlines() or ["?"])[-1][:300]}
    return json.loads(r.stdout.strip().splitlines()[-1])


out = {"default": probe(None)}
n = out["default"].get("devices", 0)
gpu = None
for i in range(min(n, 4)):
    out[f"device_{i}"] = r = probe(i)
    if gpu is None and "renderer" in r and not any(s in r["renderer"].lower() for s in SOFT):
        gpu = i
out["gpu_device_id"] = gpu
if gpu is not None:
    open(sys.argv[1], "w").write(str(gpu))
print(json.dumps(out))
EOF
cat > "$HELP/summary.py" <<'EOF'
"""steps.tsv (+ each step's log / result file) -> summary.json and summary.md. Standard library only."""
import json, os, sys

out, budget, wall, dry = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"


def last_json(text):
    """The last JSON object or list in ``text``: a whole file, else the last line that parses."""
    try:
        return json.loads(text)
    except ValueError:
        pass
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line[:1] in "{[":
            try:
                return json.loads(line)
            except ValueError:
                continue
    return None


def read(path):
    try:
        with open(path, errors="replace") as fh:
            return fh.read()
    except OSError:
        return ""


steps = []
for row in read(os.path.join(out, "steps.tsv")).splitlines():
    name, status, seconds, timeout, reason, result, command = (row.split("\t") + [""] * 7)[:7]
    log = os.path.join(out, f"{name}.log")
    text = read(log)
    data = last_json(read(result)) if result else None
    if data is None and text:
        data = last_json(text)
    tail = [x for x in text.splitlines() if x.strip()][-3:]
    steps.append({"name": name, "command": command, "status": status, "seconds": int(seconds or 0),
                  "timeout": int(timeout or 0), "reason": reason, "result": data, "tail": tail,
                  "log": os.path.basename(log) if os.path.exists(log) else None})
counts = {s: sum(x["status"] == s for x in steps) for s in ("ok", "failed", "timeout", "skipped")}
doc = {"dry_run": dry, "budget_seconds": budget, "wall_seconds": wall, "counts": counts, "steps": steps}
with open(os.path.join(out, "summary.json"), "w") as fh:
    json.dump(doc, fh, indent=2)


def cell(v, n=110):
    v = str(v).replace("|", "\\|").replace("\n", " ")
    return v if len(v) <= n else v[: n - 3] + "..."


lines = [f"# GPU check{' (dry run)' if dry else ''}", "",
         f"{wall} s of a {budget} s budget; " + ", ".join(f"{v} {k}" for k, v in counts.items()), "",
         "| step | status | seconds | timeout | reason / last output |", "|---|---|---|---|---|"]
for s in steps:
    note = s["reason"] or (s["tail"][-1] if s["tail"] else "")
    lines.append(f"| {s['name']} | {s['status']} | {s['seconds']} | {s['timeout']} | {cell(note)} |")
lines += ["", "Commands:", ""] + [f"- `{s['name']}`: `{s['command']}`" for s in steps]
with open(os.path.join(out, "summary.md"), "w") as fh:
    fh.write("\n".join(lines) + "\n")
print("\n".join(lines[:6 + len(steps)]))
EOF

# ---- bookkeeping ---------------------------------------------------------------------------------
clean() { printf '%s' "$1" | tr '\t\n' '  '; }
record() {  # name status seconds timeout reason result command
  printf '%s\t%s\t%s\t%s\t%s\t%s\t%s\n' "$1" "$2" "$3" "$4" "$(clean "$5")" "$6" "$(clean "$7")" >> "$STEPS"
}
left() { echo $(( BUDGET - (SECONDS - START) - RESERVE )); }

PY=""
PROBE="{}"
has() { [ "$(printf '%s' "$PROBE" | python3 -c "import json,sys; d=json.load(sys.stdin); k=sys.argv[1]; \
print(int(bool(d.get(k) if k in ('cuda',) else d.get('modules', {}).get(k))))" "$1" 2>/dev/null)" = 1 ]; }
SETUP_FAIL=""

why_not() {  # the first missing precondition among $1 (words), '' when all hold
  local n
  [ -z "$SETUP_FAIL" ] || { echo "$SETUP_FAIL"; return; }
  for n in $1; do
    case "$n" in
      smi) command -v nvidia-smi >/dev/null 2>&1 || { echo "no nvidia-smi on this machine (no NVIDIA driver)"; return; } ;;
      cuda) command -v nvidia-smi >/dev/null 2>&1 || { echo "no CUDA: nvidia-smi not found"; return; }
            has cuda || { echo "no CUDA: torch.cuda.is_available() is False for $PY"; return; } ;;
      sb3) has stable_baselines3 || { echo "stable-baselines3 is not installed (the bench extra)"; return; } ;;
      ray) has ray || { echo "ray is not installed (the ray extra)"; return; } ;;
      render) has mujoco && has dm_control || { echo "mujoco / dm_control are not installed for $PY"; return; } ;;
      *) has "$n" || { echo "$n is not importable by $PY"; return; } ;;
    esac
  done
}

step() {  # NAME TIMEOUT MIN NEEDS RESULT CMD
  local name=$1 tmo=$2 min=$3 needs=$4 result=$5 cmd=$6 reason status rc t0 secs l
  echo "== [$name] timeout ${tmo}s: $cmd"
  reason=$(why_not "$needs")
  l=$(left)
  if [ "$DRY" = 1 ]; then
    status=skipped; reason="dry run${reason:+; here: $reason}"
  elif [ -n "$reason" ]; then
    status=skipped
  elif [ "$l" -lt "$min" ]; then
    status=skipped; reason="budget: ${l}s left, the step needs at least ${min}s"
  fi
  if [ -n "${status:-}" ]; then
    record "$name" "$status" 0 "$tmo" "$reason" "" "$cmd"
    echo "   -> skipped: $reason"
    return
  fi
  [ "$tmo" -le "$l" ] || { tmo=$l; echo "   (timeout cut to ${tmo}s by the budget)"; }
  t0=$SECONDS
  timeout -k 10 "$tmo" bash -c "$cmd" > "$OUTDIR/$name.log" 2>&1 < /dev/null
  rc=$?
  secs=$(( SECONDS - t0 ))
  case $rc in
    0) status=ok ;;
    124|137) status=timeout; reason="killed after ${tmo}s" ;;
    *) status=failed; reason="exit $rc: $(grep -v '^\s*$' "$OUTDIR/$name.log" | tail -n 1 | cut -c1-200)" ;;
  esac
  record "$name" "$status" "$secs" "$tmo" "$reason" "$result" "$cmd"
  echo "   -> $status (${secs}s)${reason:+: $reason}"
}

# ---- setup: a Python with torch and mmds -------------------------------------------------------
echo "gpu_check: out $OUTDIR, budget ${BUDGET}s$([ "$DRY" = 1 ] && echo ', dry run')"
SETUP_LOG="$OUTDIR/setup.log"
: > "$SETUP_LOG"
t0=$SECONDS
setup_reason=""
if [ -n "$WHEELS" ]; then
  echo "== [setup] pip install --no-index --no-deps --target /tmp/mmds-gpu-check-site $WHEELS/*.whl"
  if [ "$DRY" = 0 ] && ls "$WHEELS"/*.whl >/dev/null 2>&1; then
    timeout 120 python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/mmds-gpu-check-site \
      "$WHEELS"/*.whl >> "$SETUP_LOG" 2>&1 || echo "gpu_check: installing $WHEELS failed" >> "$SETUP_LOG"
  fi
fi
if [ -x .venv/bin/python ]; then
  PY=$ROOT/.venv/bin/python
elif [ "$DRY" = 1 ]; then
  echo "== [setup] .venv missing: would run 'timeout 180 bash scripts/bootstrap.sh'"
else
  echo "== [setup] .venv missing: timeout 180 bash scripts/bootstrap.sh"
  timeout -k 10 180 bash scripts/bootstrap.sh >> "$SETUP_LOG" 2>&1 < /dev/null
  rc=$?
  if [ -x .venv/bin/python ] && [ $rc = 0 ]; then PY=$ROOT/.venv/bin/python
  else setup_reason="bootstrap failed (exit $rc, see setup.log)"; fi
fi
if [ -z "$PY" ] || ! "$PY" -c 'import torch' >/dev/null 2>&1; then  # the machine's own python3 with torch
  if python3 -c 'import torch' >/dev/null 2>&1; then
    PY=$(python3 -c 'import sys; print(sys.executable)')
    export PYTHONPATH="$ROOT/src${WHEELS:+:/tmp/mmds-gpu-check-site}${PYTHONPATH:+:$PYTHONPATH}"
    echo "gpu_check: using $PY with PYTHONPATH=$PYTHONPATH ${setup_reason:+($setup_reason)}" | tee -a "$SETUP_LOG"
  fi
fi
if [ -n "$PY" ]; then
  PROBE=$(timeout 60 "$PY" "$HELP/probe.py" 2>>"$SETUP_LOG" | tail -n 1)
  [ -n "$PROBE" ] || PROBE="{}"
fi
echo "$PROBE" >> "$SETUP_LOG"
if [ -z "$PY" ] || ! has mmds; then
  SETUP_FAIL="setup: no Python with torch and mmds${setup_reason:+ ($setup_reason)}"
  [ -n "$PY" ] && [ "$(printf '%s' "$PROBE" | grep -c '"torch": null')" = 1 ] && SETUP_FAIL="setup: torch does not import"
fi
echo "   python: ${PY:-none}; probe: $PROBE"
record setup "$([ -n "$SETUP_FAIL" ] && echo failed || echo ok)" $(( SECONDS - t0 )) 180 "${SETUP_FAIL:-$setup_reason}" \
  "" "probe $HELP/probe.py with ${PY:-no python}$([ -x .venv/bin/python ] || echo '; bootstrap if .venv is missing')"
P=${PY:-python3}
EGL_ID_FILE="$OUTDIR/egl_device_id"

# ---- the steps, most informative first ----------------------------------------------------------
step facts_gpu 45 15 "smi" "" \
  "nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap,clocks.max.sm --format=csv && nvidia-smi && '$P' '$HELP/facts_torch.py'"
step facts_egl 100 30 "render OpenGL" "" "'$P' '$HELP/facts_egl.py' '$EGL_ID_FILE'"
if [ -z "${MUJOCO_EGL_DEVICE_ID:-}" ] && [ -s "$EGL_ID_FILE" ]; then  # the GPU's EGL index, for every later step
  export MUJOCO_EGL_DEVICE_ID=$(cat "$EGL_ID_FILE")
  echo "   MUJOCO_EGL_DEVICE_ID=$MUJOCO_EGL_DEVICE_ID (the first EGL device with a hardware renderer)"
fi
step cuda_tests 150 40 "cuda pytest" "" \
  "'$P' -m pytest -p no:xdist -p no:cacheprovider -q -rs tests/test_cuda.py"
step bench_eval_finetune 60 30 "cuda" "" \
  "'$P' benchmarks/bench_eval_finetune.py --device cuda --batch-size 512 --updates 20 --rounds 3"
step bench_got 60 30 "cuda" "$OUTDIR/bench_got.json" \
  "'$P' benchmarks/bench_got.py --device cuda --batch 256 --rounds 3 --updates 10 --out '$OUTDIR/bench_got.json'"
step bench_render 60 30 "smi render" "$OUTDIR/bench_render.json" \
  "'$P' benchmarks/bench_render.py --size 84 --rounds 3 --frames-fast 1000 --frames-standard 200 --out '$OUTDIR/bench_render.json'"
step bench_pretrain 150 60 "cuda render lerobot" "$OUTDIR/bench_pretrain.json" \
  "'$P' benchmarks/bench_pretrain.py --device cuda --batch-size 256 --steps 10 --warmup 3 --methods a2c --encoders conv4,sagan --json '$OUTDIR/bench_pretrain.json'"
step bench_eval_loop 90 40 "cuda render" "$OUTDIR/bench_eval_loop.json" \
  "'$P' benchmarks/bench_eval_loop.py --arch sagan --episodes 10 --rounds 2 --out '$OUTDIR/bench_eval_loop.json'"
step bench_eval_sac 90 40 "cuda render sb3" "" \
  "'$P' benchmarks/bench_eval_sac.py --device cuda --batch-size 512 --rounds 1 --steps 250 --sb3-steps 40"
step ray_collect_gpu 90 45 "cuda render ray lerobot" "" \
  "RAY_USAGE_STATS_ENABLED=0 '$P' -m mmds collect --env dmc:cartpole-swingup --modalities rgb,depth,state --size 84 --workers 2 --episodes 4 --max-steps 100 --backend ray --ray-num-gpus 0.5 --out '$OUTDIR/ray-collect' --json; rc=\$?; rm -rf '$OUTDIR/ray-collect'; exit \$rc"

# ---- summary ---------------------------------------------------------------------------------------
echo "== [summary] python3 $HELP/summary.py -> $OUTDIR/summary.json, summary.md"
python3 "$HELP/summary.py" "$OUTDIR" "$BUDGET" $(( SECONDS - START )) "$DRY" || echo "gpu_check: the summary failed" >&2
exit 0
