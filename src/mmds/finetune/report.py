"""``mmds report RUN… --out DIR``: final-return table and learning curves of several eval runs.

Per run and evaluation condition: the final return of every seed (the last evaluation), its mean
± std, and the interquartile mean (IQM: the mean of the middle 50% of scores, scipy's
``trim_mean(·, 0.25)``) with a 95% percentile interval from a stratified bootstrap (Agarwal et al.
2021, rliable): seeds are resampled with replacement within each task (stratum), the IQM is
recomputed per resample, and the 2.5 / 97.5 percentiles are the interval. Writes
``report.json``, ``report.csv``, ``report.md`` and ``curves.png`` (all runs' learning curves, one
panel per condition).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mmds.errors import MmdsError


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all scores (rliable's ``aggregate_iqm``)."""
    from scipy.stats import trim_mean

    return float(trim_mean(np.asarray(scores, np.float64).ravel(), proportiontocut=0.25))


def stratified_bootstrap_ci(strata: list[np.ndarray], stat=iqm, reps: int = 2000, level: float = 0.95,
                            seed: int = 0) -> tuple[float, float]:
    """Percentile interval of ``stat`` over resamples that draw, within each stratum (task), as many
    seeds as it has, with replacement."""
    rng = np.random.default_rng(seed)
    strata = [np.asarray(s, np.float64).ravel() for s in strata]
    values = np.empty(reps)
    for b in range(reps):
        values[b] = stat(np.concatenate([s[rng.integers(0, len(s), len(s))] for s in strata]))
    lo, hi = np.percentile(values, [50 * (1 - level), 100 - 50 * (1 - level)])
    return float(lo), float(hi)


def _run_scores(run: Path) -> tuple[dict, dict[str, list[float]]]:
    summary_p = run / "summary.json"
    if not summary_p.is_file():
        raise MmdsError(f"{run} is not a finished `mmds eval` run (no summary.json): finish it with --resume")
    s = json.loads(summary_p.read_text())
    scores = {c: [float(v) for v in vals if v is not None] for c, vals in s["final_return"].items()}
    return s, scores


def report(runs: list[str | Path], out: str | Path, reps: int = 2000, seed: int = 0) -> dict:
    from mmds.datasets.layout import write_json_atomic
    from mmds.finetune.runner import plot_curves

    if not runs:
        raise MmdsError("give at least one run folder (the --out of `mmds eval`)")
    paths = [Path(r) for r in runs]
    for p in paths:
        if not p.is_dir():
            raise MmdsError(f"{p}: no such run folder")
    out = Path(out)
    rows, labels = [], []
    for p in paths:
        s, scores = _run_scores(p)
        labels.append(s.get("label") or p.name)
        for cond, vals in scores.items():
            x = np.array(vals)
            lo, hi = stratified_bootstrap_ci([x], reps=reps, seed=seed) if len(x) else (np.nan, np.nan)
            rows.append({"run": labels[-1], "path": str(p.resolve()), "env": s["env"], "condition": cond,
                         "seeds": len(x), "mean": float(x.mean()) if len(x) else None,
                         "std": float(x.std()) if len(x) else None, "iqm": iqm(x) if len(x) else None,
                         "iqm_ci_low": lo, "iqm_ci_high": hi, "frames": s["frames"], "scores": vals})
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "report.json", {"rows": rows, "bootstrap_reps": reps, "ci": 0.95})
    import csv

    with open(out / "report.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[k for k in rows[0] if k not in ("scores", "path")], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    (out / "report.md").write_text(markdown_table(rows))
    plot_curves(paths, out / "curves.png", labels=labels)
    return {"rows": rows, "out": str(out.resolve()), "table": str((out / "report.md").resolve()),
            "figure": str((out / "curves.png").resolve())}


def markdown_table(rows: list[dict]) -> str:
    head = "| run | condition | seeds | return mean ± std | IQM [95% CI] |\n|---|---|---|---|---|\n"
    body = "".join(f"| {r['run']} | {r['condition']} | {r['seeds']} | {r['mean']:.1f} ± {r['std']:.1f} | "
                   f"{r['iqm']:.1f} [{r['iqm_ci_low']:.1f}, {r['iqm_ci_high']:.1f}] |\n" for r in rows)
    return head + body
