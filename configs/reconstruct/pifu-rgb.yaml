# The shipped RGB multi-view PIFu (reconstruct/models/pifu-rgb.pt). Reproduce it with:
#   rig pifu data --config configs/reconstruct/pifu-data.yaml --out runs/pifu-data
#   rig pifu train --config configs/reconstruct/pifu-rgb.yaml            # -> runs/pifu/pifu-rgb/
#   rig pifu export runs/pifu/pifu-rgb/best.pt --out reconstruct/models/pifu-rgb.pt
kind: pifu-training
name: pifu-rgb
description: colour images and silhouettes only, 4 views of 256 px, 1 hourglass stack
net:
  variant: rgb
  image_size: 256
  stem_channels: 32
  hg_stacks: 1
  hg_depth: 3
  hg_channels: 64
  feature_channels: 64
  view_mlp: [128, 128]
  fused_mlp: [128, 64]
  tpsdf_trunc_m: 0.03
  colour: true
train_data: [../../runs/pifu-data/train]   # relative to this file
val_data: [../../runs/pifu-data/val]       # held-out subjects
optim:
  epochs: 24
  batch_size: 2
  lr: 0.001
  lr_final_ratio: 0.1
  points_per_step: 4096
  colour_per_step: 2048
  augment: true
  seed: 0
  threads: 1          # two runs share this 2-core machine; 0 = torch's default
  checkpoint_every: 50
