# `aircopred` (DHD's data settings on Air-Co-Pred) sized for a smoke run on a CPU: the `cpu` model's widths
# (a 1.5 M-parameter Swin, C = 32, slim heads), images 240×112 (1600×900 scaled by 0.15, the bottom 112 rows
# as DHD's top crop keeps them), the BEV [-50, 50]² m at 1 m (100 × 100).
#   rsdfm train --config aircopred-cpu --data fixtures/aircopred-tiny --out runs/aircopred-cpu --set train.max_steps=20
base: aircopred
grid: {resolution: 1.0}
data: {crop_top: null}
model:
  channels: 32
  encoder:
    image_height: 112
    image_width: 240
    embed_dim: 40
    depths: [2, 2, 4]
    num_heads: [2, 4, 8]
    drop_path: 0.05
    neck_stages: [1, 2]
    neck_channels: 64
  gbg: {num_bins: 48}
  head: {head_channels: 32}
  seg: {hidden: 32}
  pred: {hidden: 16, depth: 2}
train:
  epochs: 1
  batch_size: 1
  lr: 1.0e-3
  warmup_steps: 10
  num_threads: 2
