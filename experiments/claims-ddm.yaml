# DDM's claim (DDM Table 2 / A4): under its masking (20% of one random image stream per step,
# condition occlusion, train and test) DDM beats DeepMDP beats DrQ. Joint protocol: SAC with the
# method's losses from the first step (--encoder scratch --aux ddm|deepmdp; DrQ = scratch), RGB + depth,
# with `state` (the ceiling) and `blind` (constant features: the floor) references.
# Sized for a 2-core CPU; the papers' scale on a GPU:
#   mmds sweep experiments/claims-ddm.yaml --set defaults.frames=500k --set defaults.size=84 \
#     --set defaults.options.batch_size=128 --set defaults.options.hidden=1024 --set defaults.device=cuda \
#     --set resources.gpus=1
out: runs/claims/ddm
seeds: 5
defaults:
  env: dmc:cartpole-balance
  size: 64
  frames: 10k
  eval_every: 2500
  eval_episodes: 5
  options: {batch_size: 64, hidden: 256, seed_steps: 250}
runs:
  state: {encoder: state, condition: occlusion, eval_conditions: [occlusion]}
  blind: {encoder: blind, condition: occlusion, eval_conditions: [occlusion]}
  ddm: {encoder: scratch, aux: ddm, modalities: [rgb, depth], condition: occlusion, eval_conditions: [occlusion, normal]}
  deepmdp: {encoder: scratch, aux: deepmdp, modalities: [rgb, depth], condition: occlusion,
            eval_conditions: [occlusion, normal]}
  drq: {encoder: scratch, modalities: [rgb, depth], condition: occlusion, eval_conditions: [occlusion, normal]}
