"""The PPO training loop of one seed: vectorised rollouts, GAE, clipped updates, evaluation."""

from __future__ import annotations

import numpy as np
import torch

from mmds.finetune.observe import to_inputs
from mmds.finetune.seed_run import Features, SeedRun, episode_metrics, make_eval_env


def ppo_loop(run: SeedRun) -> dict:
    cfg, acfg, feat = run.cfg, run.acfg, run.feat
    if cfg.resume and run.ckpt.is_file():
        run.load()
        if run.progress:
            run.progress(run.frame)
    else:
        for n in ("metrics.jsonl", "train.jsonl"):
            (run.folder / n).unlink(missing_ok=True)
    N, T = acfg.num_envs, acfg.rollout_steps
    envs = [make_eval_env(cfg, run.source, cfg.condition, run.seed * 100 + i) for i in range(N)]
    feats = [feat] + [Features(run.source, run.finetune, run.device) for _ in range(N - 1)]
    for f in feats[1:]:
        f.encoder = feat.encoder
    rows = [f.observe(e.reset(seed=int(run.rng.integers(2**31)))[0], True) for f, e in zip(feats, envs, strict=True)]
    ep_ret = np.zeros(N)

    def stacked() -> dict[str, np.ndarray]:
        """{feature: (N, S, C, H, W)}: every environment's current frame stack, gathered once."""
        cur = [f.pipe.current() for f in feats]
        return {k: np.stack([c[k] for c in cur]) for k in feat.keys}

    def batch_of(rs: list[dict], frames: dict | None = None):
        if run.finetune:
            return to_inputs(frames if frames is not None else stacked(), run.device)
        return torch.from_numpy(np.stack([r["h"] for r in rs])).to(run.device)

    while run.frame < cfg.frames:
        run.maybe_evaluate()
        obs_buf, act_buf, logp_buf, val_buf = [], [], [], []
        rew, disc, done_buf, next_val = (np.zeros((T, N), np.float32) for _ in range(4))
        finished, finals = [], []
        for t in range(T):
            frames = stacked() if run.finetune else None
            x = batch_of(rows, frames)
            a, logp, v = run.agent.act(x, gen=run.gen)
            obs_buf.append(frames if run.finetune else x.cpu())
            act_buf.append(a.cpu())
            logp_buf.append(logp.cpu())
            val_buf.append(v.cpu().numpy())
            for i, env in enumerate(envs):
                obs, r, term, trunc, info = env.step(run.env_action(a[i].cpu().numpy()))
                rew[t, i], disc[t, i], done_buf[t, i] = r, 0.0 if term else 1.0, float(term or trunc)
                ep_ret[i] += r
                if term or trunc:  # value of the final observation, then a fresh episode
                    last = feats[i].observe(obs, False)
                    next_val[t, i] = 0.0 if term else float(run.agent.value(feats[i].agent_input(last)).item())
                    finished.append(ep_ret[i])
                    finals.append(info)
                    ep_ret[i] = 0.0
                    run.episode += 1
                    rows[i] = feats[i].observe(env.reset(seed=int(run.rng.integers(2**31)))[0], True)
                else:
                    rows[i] = feats[i].observe(obs, False)
            if run.agent.scaler is not None:
                rew[t] = run.agent.scaler(rew[t], done_buf[t])
            run.frame += N * run.action_repeat
            if run.progress:
                run.progress(N * run.action_repeat)
        last_v = run.agent.value(batch_of(rows)).cpu().numpy()
        vals = np.stack(val_buf)
        for t in range(T):  # V(o_t+1): the next step's value unless the episode ended at t
            nv = vals[t + 1] if t + 1 < T else last_v
            next_val[t] = np.where(done_buf[t] > 0, next_val[t], nv)
        adv, ret = run.agent.gae(rew, disc, vals, next_val, done_buf, acfg.discount, acfg.gae_lambda)
        if run.finetune:
            obs_all = {k: np.concatenate([o[k] for o in obs_buf]) for k in feat.keys}
            obs_t = to_inputs(obs_all, run.device)
        else:
            obs_t = torch.cat(obs_buf).to(run.device)
        m = run.agent.update(obs_t, torch.cat(act_buf).to(run.device), torch.cat(logp_buf).to(run.device),
                             torch.from_numpy(adv.reshape(-1)).to(run.device),
                             torch.from_numpy(ret.reshape(-1)).to(run.device), run.rng)
        run.log("train.jsonl", {"frame": run.frame, "episodes": run.episode,
                                "return": float(np.mean(finished)) if finished else None, **episode_metrics(finals),
                                **m})
        if run.frame < cfg.frames:
            run.save({})
    run.final_evaluate()
    run.save({})
    for e in envs:
        e.close()
    return run.finish()
