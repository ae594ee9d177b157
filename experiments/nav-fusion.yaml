# Depth Matters' comparison on nav:pointgoal (GoT-SAC, the paper's Table 1 settings): RGB-D early fusion
# (the proposal, Variant A) vs four stacked RGB frames (Huang et al.'s GoT-SAC baseline), and early vs
# parallel vs late fusion (Variants B, C), with a `state` reference (goal and velocities only).
# The paper trains 500 episodes of up to 300 steps (150k steps) at 128 x 160, width 256, on a GPU; this
# file is what a 2-core CPU affords: a 6x5 m arena, 100-step episodes, 80x64 images (an 8 x 8 grid of
# 8 x 10 patches: 64 tokens, the paper's sequence length), width 128, batch 32. The GPU-scale command:
#   mmds sweep experiments/nav-fusion.yaml --set defaults.size=160x128 --set defaults.frames=150k \
#     --set defaults.options.batch_size=128 --set defaults.eval_every=15k --set defaults.eval_episodes=50 \
#     --set defaults.env_options='{arena: 14x8, obstacles: 3, min_goal_distance: 6, max_steps: 300}' \
#     --set defaults.encoder_options.width=256 --set defaults.device=cuda --set resources.gpus=1
# The expert's success on the same evaluation episodes: experiments/nav_expert.py.
out: runs/nav
seeds: 3
defaults:
  env: nav:pointgoal
  size: 80x64
  frames: 3000
  eval_every: 1500
  eval_episodes: 10
  eval_conditions: [normal, layouts=test]
  env_options: {arena: 6x5, obstacles: 3, min_goal_distance: 2.5, max_steps: 100}
  options: {batch_size: 32, seed_steps: 300}
  encoder_options: {width: 128}
runs:
  state: {encoder: state, encoder_options: {}}
  rgbd-early: {encoder: got, mode: finetune, modalities: [rgb, depth], frame_stack: 1, fusion: early}
  4rgb: {encoder: got, mode: finetune, modalities: [rgb], frame_stack: 4, fusion: early}
  rgbd-parallel: {encoder: got, mode: finetune, modalities: [rgb, depth], frame_stack: 1, fusion: parallel}
  rgbd-late: {encoder: got, mode: finetune, modalities: [rgb, depth], frame_stack: 1, fusion: late}
  # the modality ablation (Depth Matters Table 3), on with: mmds sweep ... (uncomment)
  # gd: {encoder: got, mode: finetune, modalities: [gray, depth], frame_stack: 1, fusion: early}
  # 4gd: {encoder: got, mode: finetune, modalities: [gray, depth], frame_stack: 4, fusion: early}
  # 4rgbd: {encoder: got, mode: finetune, modalities: [rgb, depth], frame_stack: 4, fusion: early}
