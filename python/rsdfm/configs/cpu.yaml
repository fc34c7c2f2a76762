# Sized for a 2-core CPU (the shipped checkpoint): images 144×256, a 1.5 M-parameter Swin (embed 40,
# depths 2-2-4), C = 32, 48 relative depth bins, BEV [-75, 75]² m at 1.5 m (100×100), HLFDC M = 4.
# The paper's three tasks (from `paper`): detection, instance segmentation, and prediction from the
# present and 2 past keyframes (1 s) over 4 future ones (2 s), as PowerBEV; the task heads slimmed to
# the 100×100 grid and C = 32.
base: paper
grid: {resolution: 1.5}
model:
  channels: 32
  encoder:
    image_height: 144
    image_width: 256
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
# Training stops after 100 min of step time (the cosine schedule decays over that budget) or 20 epochs.
# The paper's lr of 2e-4 is for 20 GPU epochs at batch 8; at batch 1 and a one-hour budget the model
# underfits with it, while 1e-3 still trains stably (a 2-frame overfit reaches mAP 0.89 in 200 steps).
train:
  epochs: 20
  batch_size: 1
  lr: 1.0e-3
  warmup_steps: 100
  val_every_epochs: 1
  time_budget_minutes: 100
  # Both cores of the machine for the one run (the ablations, trained side by side, use one each).
  num_threads: 2
