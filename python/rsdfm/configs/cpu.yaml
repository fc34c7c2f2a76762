# Sized for a 2-core CPU (the shipped checkpoint): images 144×256, a 1.5 M-parameter Swin (embed 40,
# depths 2-2-4), C = 32, 48 relative depth bins, BEV [-75, 75]² m at 1.5 m (100×100), HLFDC M = 4.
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
# Training stops after 60 min of step time (the cosine schedule decays over that budget) or 20 epochs.
# The paper's lr of 2e-4 is for 20 GPU epochs at batch 8; at batch 1 and a one-hour budget the model
# underfits with it, while 1e-3 still trains stably (a 2-frame overfit reaches mAP 0.89 in 200 steps).
train:
  epochs: 20
  batch_size: 1
  lr: 1.0e-3
  warmup_steps: 100
  val_every_epochs: 1
  time_budget_minutes: 60
  # One intra-op thread: the ablation runs train side by side, one process per core, and OpenMP
  # threads spinning against each other on 2 cores are slower than one thread each.
  num_threads: 1
