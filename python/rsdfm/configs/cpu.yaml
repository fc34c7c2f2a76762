# Sized for a 2-core CPU (the shipped checkpoint): images 144×256, a 1.5 M-parameter Swin (embed 40,
# depths 2-2-4), C = 32, 48 relative depth bins, BEV [-75, 75]² m at 1.5 m (100×100), HLFDC M = 4.
base: paper
model:
  channels: 32
  bev: {resolution: 1.5}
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
# Training stops after 30 min of step time (the schedule decays over that budget) or 10 epochs.
train:
  epochs: 10
  batch_size: 1
  warmup_steps: 50
  val_every_epochs: 2
  time_budget_minutes: 30
  # One intra-op thread: on the 2 shared cores of this machine two OpenMP threads spin against other
  # processes; one thread measured 3-4x faster per step under that load.
  num_threads: 1
