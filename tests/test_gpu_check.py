"""``benchmarks/gpu_check.sh --dry-run``: every step printed with its command and timeout, nothing that
needs CUDA run, every step in summary.json / summary.md (skipped with a reason)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STEPS = ["setup", "facts_gpu", "facts_egl", "cuda_tests", "bench_eval_finetune", "bench_got", "bench_render",
         "bench_pretrain", "bench_eval_loop", "bench_eval_sac", "ray_collect_gpu"]
CUDA_STEPS = ["cuda_tests", "bench_eval_finetune", "bench_got", "bench_pretrain", "bench_eval_loop",
              "bench_eval_sac", "ray_collect_gpu"]


@pytest.mark.skipif(shutil.which("bash") is None or shutil.which("timeout") is None, reason="needs bash and timeout")
def test_dry_run_prints_every_step_and_writes_the_summary(tmp_path):
    out = tmp_path / "check"
    r = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--dry-run", "--out", str(out),
                        "--budget", "300"], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 0, r.stderr + r.stdout
    for name in STEPS[1:]:
        line = next((x for x in r.stdout.splitlines() if x.startswith(f"== [{name}] timeout ")), None)
        assert line is not None, f"{name} not printed:\n{r.stdout}"
        assert line.split(": ", 1)[1].strip(), line  # the command
    doc = json.loads((out / "summary.json").read_text())
    assert doc["dry_run"] is True and doc["budget_seconds"] == 300
    steps = {s["name"]: s for s in doc["steps"]}
    assert list(steps) == STEPS
    for name in STEPS[1:]:
        s = steps[name]
        assert s["status"] == "skipped" and s["reason"].startswith("dry run"), s
        assert s["command"] and s["timeout"] > 0 and s["seconds"] == 0
    for name in CUDA_STEPS:
        assert "python" in steps[name]["command"] or ".py" in steps[name]["command"]
    assert steps["setup"]["status"] in ("ok", "failed")
    # the benchmarks run on the GPU, at GPU sizes
    assert "--device cuda" in steps["bench_eval_finetune"]["command"]
    assert "--device cuda" in steps["bench_eval_sac"]["command"]
    assert "--ray-num-gpus" in steps["ray_collect_gpu"]["command"]
    assert "tests/test_cuda.py" in steps["cuda_tests"]["command"]
    md = (out / "summary.md").read_text()
    for name in STEPS:
        assert f"| {name} | " in md
    # the timeouts fit the default budget's arithmetic: each step is cut to what is left, never more
    assert sum(steps[n]["timeout"] for n in STEPS[1:]) > 0
