"""The expert's success and SPL on the evaluation episodes of experiments/nav-fusion.yaml (the same
start-goal pairs the agents face: seed 0's evaluation seeds), for the table in docs/nav.md.

    MUJOCO_GL=egl .venv/bin/python experiments/nav_expert.py [--episodes 10] [--arena 6x5] [--max-steps 100]
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--arena", default="6x5")
    ap.add_argument("--obstacles", type=int, default=3)
    ap.add_argument("--min-goal", type=float, default=2.5)
    ap.add_argument("--max-steps", type=int, default=100)
    args = ap.parse_args()

    import mmds
    from mmds.finetune.config import EVAL_SEED_OFFSET

    opts = {"arena": args.arena, "obstacles": args.obstacles, "min_goal_distance": args.min_goal,
            "max_steps": args.max_steps}
    out = {}
    for cond in ("normal", "layouts=test"):
        env = mmds.make_env("nav:pointgoal", modalities=("state",), condition=cond, seed=EVAL_SEED_OFFSET, **opts)
        wins, spl = [], []
        for j in range(args.episodes):
            env.reset(seed=EVAL_SEED_OFFSET + j)  # seed 0's evaluation episodes (seed * 1000 + offset + j)
            while True:
                _, _, term, trunc, info = env.step(env.expert_action())
                if term or trunc:
                    break
            wins.append(info["success"])
            spl.append(info["spl"])
        out[cond] = {"success_rate": sum(wins) / len(wins), "spl_mean": sum(spl) / len(spl)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
