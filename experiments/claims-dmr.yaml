# DMR's claim (DMR Table 1): DMR on RGB + events beats the RGB-only agent (its single-modality
# baseline, DeepMDP) at the held-out `midnight`; joint protocol, trained under `normal`, with `state`
# and `blind` references. Sized for a 2-core CPU; GPU scale as in claims-ddm.yaml.
out: runs/claims/dmr
seeds: 5
defaults:
  env: dmc:cartpole-balance
  size: 64
  frames: 10k
  eval_every: 2500
  eval_episodes: 5
  eval_conditions: [normal, midnight]
  options: {batch_size: 64, hidden: 256, seed_steps: 250}
runs:
  state: {encoder: state}
  blind: {encoder: blind}
  dmr-rgb-events: {encoder: scratch, aux: dmr, modalities: [rgb, events]}
  deepmdp-rgb: {encoder: scratch, aux: deepmdp, modalities: [rgb]}
