# Linear-probe check of every pretraining method against the untrained (`random`) encoder: one
# cartpole-swingup random-policy dataset (RGB + depth + state, 84x84); each method pretrained with the
# same encoder architecture, steps and batch; then `mmds probe` (ridge from frozen features to the
# physics state, R^2 per dimension on the dataset's last 30% of episodes, which pretraining also saw:
# the probe measures what the features encode). Results: OUT/pretrain/<method>/probe.json.
out: runs/probe-check
datasets:
  random: {env: "dmc:cartpole-swingup", episodes: 20, max_steps: 100, size: 84, modalities: [rgb, depth, state]}
pretrain:
  random: {method: random, data: "dataset:random", encoder: conv4, steps: 500, batch_size: 32, probe: true}
  a2c: {method: a2c, data: "dataset:random", encoder: conv4, steps: 500, batch_size: 32, probe: true}
  dmr: {method: dmr, data: "dataset:random", encoder: conv4, steps: 500, batch_size: 32, probe: true}
  ddm: {method: ddm, data: "dataset:random", encoder: conv4, steps: 500, batch_size: 32, probe: true}
  curl: {method: curl, data: "dataset:random", encoder: conv4, steps: 500, batch_size: 32, probe: true}
  ae: {method: ae, data: "dataset:random", encoder: conv4, steps: 500, batch_size: 32, probe: true}
  deepmdp: {method: deepmdp, data: "dataset:random", encoder: conv4, steps: 500, batch_size: 32, probe: true}
