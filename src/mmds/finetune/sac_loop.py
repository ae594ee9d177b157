"""The SAC training loop of one seed: act, store each frame once, update, evaluate, checkpoint."""

from __future__ import annotations

import time

import numpy as np
import torch

from mmds.finetune.seed_run import NAV_METRICS, SeedRun, make_eval_env


def sac_loop(run: SeedRun) -> dict:
    from mmds.finetune.replay import FrameReplay

    cfg, acfg, feat = run.cfg, run.acfg, run.feat
    cols, stack = feat.columns(run.state_dim)
    total_steps = -(-cfg.frames // run.action_repeat)
    # one frame per step plus each episode's first frame (episodes are >= 10 steps)
    capacity = min(acfg.replay_size, total_steps + total_steps // 10 + 16)
    replay = FrameReplay(cols, run.action_dim, capacity=capacity, stack=stack)
    step = 0
    if cfg.resume and run.ckpt.is_file():
        ck = run.load()
        if run.aux is not None:
            run.aux.load_state_dict(ck["aux"])
            run.aux_opt.load_state_dict(ck["aux_opt"])
        replay.load(run.folder / "replay", ck["replay_frames"], ck["replay_start"])
        step = ck["step"]
        if run.progress:
            run.progress(run.frame)
    else:
        for n in ("metrics.jsonl", "train.jsonl"):
            (run.folder / n).unlink(missing_ok=True)
    env = make_eval_env(cfg, run.source, cfg.condition, run.seed)
    last_ckpt = run.frame

    def save():
        replay.save(run.folder / "replay")
        aux = {"aux": run.aux.state_dict(), "aux_opt": run.aux_opt.state_dict()} if run.aux is not None else {}
        run.save({"step": step, "replay_frames": replay.n, "replay_start": replay.n, **aux})  # next episode: n

    while run.frame < cfg.frames:
        run.maybe_evaluate()
        obs, _ = env.reset(seed=int(run.rng.integers(2**31)))
        row = feat.observe(obs, True)
        replay.add_first(row)
        ret, done, stats, ep_steps, info = 0.0, False, [], 0, {}
        t_ep = time.perf_counter()
        while not done and run.frame < cfg.frames:
            if step < acfg.seed_steps:
                a = run.rng.uniform(-1, 1, run.action_dim).astype(np.float32)
            else:
                a = run.agent.act(feat.agent_input(row), gen=run.gen)[0].cpu().numpy()
            obs, r, term, trunc, info = env.step(run.env_action(a))
            done = term or trunc
            row = feat.observe(obs, False)
            replay.add(a, r, 0.0 if term else 1.0, row)
            ret += r
            step += 1
            ep_steps += 1
            run.frame += run.action_repeat
            if step >= acfg.seed_steps and len(replay) >= 1:
                b = replay.sample(acfg.batch_size, run.rng)
                stats.append(run.agent.update(feat.batch_input(b, "obs"), torch.from_numpy(b["action"]).to(run.device),
                                              torch.from_numpy(b["reward"]).to(run.device),
                                              torch.from_numpy(b["discount"]).to(run.device),
                                              feat.batch_input(b, "next"), gen=run.gen))
                if run.aux is not None:
                    stats[-1]["aux_loss"] = run.aux_update(b)
            if run.progress:
                run.progress(run.action_repeat)
        run.episode += 1
        means = {k: float(np.mean([s[k] for s in stats if k in s])) for k in dict.fromkeys(k for s in stats for k in s)}
        nav = {k: info[k] for k in NAV_METRICS if k in info}  # nav: the episode's success, SPL, collisions
        run.log("train.jsonl", {"frame": run.frame, "episode": run.episode, "return": ret, "steps": ep_steps, **nav,
                                "fps": round(ep_steps * run.action_repeat / max(time.perf_counter() - t_ep, 1e-9), 1),
                                **means})
        if run.frame - last_ckpt >= cfg.checkpoint_every and run.frame < cfg.frames:
            save()
            last_ckpt = run.frame
    run.final_evaluate()
    save()
    env.close()
    return run.finish()
