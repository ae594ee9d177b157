"""The PPO training loop of one seed: vectorised rollouts, GAE, clipped updates, evaluation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from mmds.finetune.observe import to_inputs
from mmds.finetune.seed_run import Features, SeedRun, episode_metrics, make_eval_env


@dataclass
class _Envs:
    """The N environments of a seed, one feature pipe each, their current rows and episode returns."""

    run: SeedRun
    envs: list
    feats: list[Features]
    rows: list[dict] = field(default_factory=list)
    ep_ret: np.ndarray | None = None

    def reset(self, i: int) -> None:
        self.rows[i] = self.feats[i].observe(self.envs[i].reset(seed=int(self.run.rng.integers(2**31)))[0], True)

    def stacked(self) -> dict[str, np.ndarray]:
        """{feature: (N, S, C, H, W)}: every environment's current frame stack, gathered once."""
        cur = [f.pipe.current() for f in self.feats]
        return {k: np.stack([c[k] for c in cur]) for k in self.run.feat.keys}

    def batch(self, frames: dict | None = None) -> torch.Tensor | dict:
        """The agent's input for every environment: frames (fine-tuning) or cached features."""
        if self.run.finetune:
            return to_inputs(frames if frames is not None else self.stacked(), self.run.device)
        return torch.from_numpy(np.stack([r["h"] for r in self.rows])).to(self.run.device)


def _make_envs(run: SeedRun) -> _Envs:
    n = run.acfg.num_envs
    envs = [make_eval_env(run.cfg, run.source, run.cfg.condition, run.seed * 100 + i) for i in range(n)]
    feats = [run.feat] + [Features(run.source, run.finetune, run.device) for _ in range(n - 1)]
    for f in feats[1:]:
        f.encoder = run.feat.encoder
    vec = _Envs(run, envs, feats, rows=[{}] * n, ep_ret=np.zeros(n))
    for i in range(n):
        vec.reset(i)
    return vec


def _rollout(vec: _Envs) -> dict:
    """T steps of every environment; the buffers of one PPO update (rewards scaled, next values filled)."""
    run, T, N = vec.run, vec.run.acfg.rollout_steps, len(vec.envs)
    buf = {"obs": [], "act": [], "logp": [], "val": [], "finished": [], "finals": []}
    rew, disc, done, next_val = (np.zeros((T, N), np.float32) for _ in range(4))
    for t in range(T):
        frames = vec.stacked() if run.finetune else None
        x = vec.batch(frames)
        a, logp, v = run.agent.act(x, gen=run.gen)
        buf["obs"].append(frames if run.finetune else x.cpu())
        buf["act"].append(a.cpu())
        buf["logp"].append(logp.cpu())
        buf["val"].append(v.cpu().numpy())
        for i, env in enumerate(vec.envs):
            obs, r, term, trunc, info = env.step(run.env_action(a[i].cpu().numpy()))
            rew[t, i], disc[t, i], done[t, i] = r, 0.0 if term else 1.0, float(term or trunc)
            vec.ep_ret[i] += r
            if term or trunc:  # value of the final observation, then a fresh episode
                last = vec.feats[i].observe(obs, False)
                next_val[t, i] = 0.0 if term else float(run.agent.value(vec.feats[i].agent_input(last)).item())
                buf["finished"].append(vec.ep_ret[i])
                buf["finals"].append(info)
                vec.ep_ret[i] = 0.0
                run.episode += 1
                vec.reset(i)
            else:
                vec.rows[i] = vec.feats[i].observe(obs, False)
        if run.agent.scaler is not None:
            rew[t] = run.agent.scaler(rew[t], done[t])
        run.frame += N * run.action_repeat
        if run.progress:
            run.progress(N * run.action_repeat)
    last_v = run.agent.value(vec.batch()).cpu().numpy()
    vals = np.stack(buf["val"])
    for t in range(T):  # V(o_t+1): the next step's value unless the episode ended at t
        nv = vals[t + 1] if t + 1 < T else last_v
        next_val[t] = np.where(done[t] > 0, next_val[t], nv)
    return buf | {"rew": rew, "disc": disc, "done": done, "next_val": next_val, "vals": vals}


def _update(run: SeedRun, buf: dict) -> dict:
    """GAE over the rollout, then the clipped PPO update; its stats."""
    acfg, dev = run.acfg, run.device
    adv, ret = run.agent.gae(buf["rew"], buf["disc"], buf["vals"], buf["next_val"], buf["done"], acfg.discount,
                             acfg.gae_lambda)
    if run.finetune:
        obs_t = to_inputs({k: np.concatenate([o[k] for o in buf["obs"]]) for k in run.feat.keys}, dev)
    else:
        obs_t = torch.cat(buf["obs"]).to(dev)
    return run.agent.update(obs_t, torch.cat(buf["act"]).to(dev), torch.cat(buf["logp"]).to(dev),
                            torch.from_numpy(adv.reshape(-1)).to(dev), torch.from_numpy(ret.reshape(-1)).to(dev),
                            run.rng)


def ppo_loop(run: SeedRun) -> dict:
    cfg = run.cfg
    if cfg.resume and run.ckpt.is_file():
        run.load()
        if run.progress:
            run.progress(run.frame)
    else:
        for n in ("metrics.jsonl", "train.jsonl"):
            (run.folder / n).unlink(missing_ok=True)
    vec = _make_envs(run)
    while run.frame < cfg.frames:
        run.maybe_evaluate()
        buf = _rollout(vec)
        m = _update(run, buf)
        finished = buf["finished"]
        run.log("train.jsonl", {"frame": run.frame, "episodes": run.episode,
                                "return": float(np.mean(finished)) if finished else None,
                                **episode_metrics(buf["finals"], cfg.family.metrics), **m})
        if run.frame < cfg.frames:
            run.save({})
    run.final_evaluate()
    run.save({})
    for e in vec.envs:
        e.close()
    return run.finish()
