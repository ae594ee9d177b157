# A2C's claim (A2C §5.1): its attention-augmented contrastive encoder beats the attention-removed one,
# the autoencoder and an untrained encoder as a frozen representation. All four are the A2C
# architecture (sagan, Table 2) pretrained offline on one random-policy dataset of RGB + depth, then
# frozen; SAC on their features, with `state` and `blind` references. Sized for a 2-core CPU; GPU
# scale: --set pretrain.a2c.steps=10000 (and the others), defaults as in claims-ddm.yaml.
out: runs/claims/a2c
seeds: 5
defaults:
  env: dmc:cartpole-balance
  size: 64
  frames: 10k
  eval_every: 2500
  eval_episodes: 5
  options: {batch_size: 64, hidden: 256, seed_steps: 250}
datasets:
  random: {env: "dmc:cartpole-balance", episodes: 20, max_steps: 100, size: 64, modalities: [rgb, depth, state]}
pretrain:
  a2c: {method: a2c, data: "dataset:random", encoder: sagan, steps: 1000, batch_size: 64}
  a2c-noattn: {method: a2c, data: "dataset:random", encoder: sagan, no_attention: true, steps: 1000, batch_size: 64}
  ae: {method: ae, data: "dataset:random", encoder: sagan, steps: 1000, batch_size: 64}
  random: {method: random, data: "dataset:random", encoder: sagan, steps: 1000, batch_size: 64}
runs:
  state: {encoder: state}
  blind: {encoder: blind}
  a2c: {encoder: "pretrain:a2c", mode: frozen}
  a2c-noattn: {encoder: "pretrain:a2c-noattn", mode: frozen}
  ae: {encoder: "pretrain:ae", mode: frozen}
  random: {encoder: "pretrain:random", mode: frozen}
