# The documented small experiment of docs/eval.md: pretrained encoders frozen vs scratch and state.
# cartpole-swingup, RGB + depth at 84x84, one random-policy dataset; a2c, dmr, ddm and random (conv4,
# the same steps and batch) frozen, scratch (DrQ-style fine-tuned conv4) and state; SAC, evaluated on
# normal and the held-out midnight.
out: runs/eval-experiment
seeds: 3
defaults:
  env: dmc:cartpole-swingup
  modalities: [rgb, depth]
  frames: 10k
  eval_every: 2500
  eval_episodes: 5
  eval_conditions: [normal, midnight]
  options: {batch_size: 128, hidden: 256, seed_steps: 250}
datasets:
  random: {env: "dmc:cartpole-swingup", episodes: 20, max_steps: 100, size: 84, modalities: [rgb, depth, state]}
pretrain:
  a2c: {method: a2c, data: "dataset:random", encoder: conv4, steps: 500, batch_size: 32}
  dmr: {method: dmr, data: "dataset:random", encoder: conv4, steps: 500, batch_size: 32}
  ddm: {method: ddm, data: "dataset:random", encoder: conv4, steps: 500, batch_size: 32}
  random: {method: random, data: "dataset:random", encoder: conv4, steps: 500, batch_size: 32}
runs:
  state: {encoder: state, modalities: []}
  a2c: {encoder: "pretrain:a2c", mode: frozen}
  dmr: {encoder: "pretrain:dmr", mode: frozen}
  ddm: {encoder: "pretrain:ddm", mode: frozen}
  random: {encoder: "pretrain:random", mode: frozen}
  scratch: {encoder: scratch, mode: finetune}
