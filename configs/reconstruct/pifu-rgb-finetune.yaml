# Stage 2 of the shipped RGB multi-view PIFu (reconstruct/models/pifu-rgb.pt): the stage-1 model
# (configs/reconstruct/pifu-rgb.yaml, 60 training subjects) trained further on 120 subjects. Reproduce it with:
#   rig pifu data --config configs/reconstruct/pifu-data.yaml --out runs/pifu-data            # 60 subjects
#   rig pifu train --config configs/reconstruct/pifu-rgb.yaml                                 # stage 1
#   cp -r runs/pifu-data runs/pifu-data-120                                                   # optional: reuse
#   rig pifu data --config configs/reconstruct/pifu-data.yaml --out runs/pifu-data-120 --subjects 120
#   rig pifu train --config configs/reconstruct/pifu-rgb-finetune.yaml                        # stage 2
#   rig pifu export runs/pifu/pifu-rgb-finetune/best.pt --out reconstruct/models/pifu-rgb.pt
kind: pifu-training
name: pifu-rgb-finetune
description: the stage-1 RGB model trained further on twice its subjects (colour images and silhouettes, 4 views)
init: ../../runs/pifu/pifu-rgb/best.pt        # warm start (relative to this file); optimizer and schedule fresh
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
train_data: [../../runs/pifu-data-120/train]  # 120 subjects x 4 frames
val_data: [../../runs/pifu-data-120/val]      # the same 5 held-out subjects as stage 1
optim:
  epochs: 12
  batch_size: 2
  lr: 0.0005
  lr_final_ratio: 0.1
  points_per_step: 4096
  colour_per_step: 2048
  augment: true
  seed: 1
  threads: 2
  checkpoint_every: 50
