# A simulated PIFu training dataset: `rig pifu data --config configs/reconstruct/pifu-data.yaml --out runs/pifu-data`.
# 60 training subjects x 4 frames and 5 held-out subjects x 2 frames: 250 examples (the shipped models' data);
# the first 130 took 11 min on this 2-core machine while it was shared, the 30 subjects added later 4 min.
kind: pifu-data
rig: ../rigs/sim-4cam.yaml          # camera layout (relative to this file); a studio names its own rig
calibration: null                   # or a calibration file (rig calibrate solve): its cameras replace the rig's
seed: 0                             # every subject's seed derives from it; val seeds never equal train seeds
train: {subjects: 60, frames: 4}    # frames spread evenly over each subject's motion
val: {subjects: 5, frames: 2}
motions: [stand, turn_around, walk_in_place, wave, squat, arms_raised]
garments:
  tops: {t-shirt: 3, long-sleeve: 2, sleeveless: 1, none: 0}
  bottoms: {trousers: 3, shorts: 1, skirt: 2, none: 0}
  shoes: 0.9
  hair: 0.8
appearance:
  texture_kinds: null               # null: the simulator's mix (mostly plain; stripes, checks, plaid, noise)
  sleeve_jitter: 0.1
placement: {position_jitter_m: 0.15, heading_deg: [0, 360]}
size: 256                           # view crop, pixels
samples: {points: 20000, colour: 8000}
background: false                   # true: an empty-stage take removes the background (as fusion's --background)
