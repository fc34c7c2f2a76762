# A seconds-per-step model for tests and smoke runs: 64×112 images, BEV 30×30 at 5 m, detection only
# (`tiny-tasks` adds the other two tasks).
base: cpu
grid: {resolution: 5.0, short_half_extent: 37.5}
model:
  channels: 16
  tasks: [det]
  encoder: {image_height: 64, image_width: 112, embed_dim: 16, depths: [1, 1, 1], num_heads: [1, 2, 4], neck_channels: 16}
  gbg: {num_bins: 12}
  collaboration: {hlfdc: {window: 3, num_heads: 2}}
  head: {head_channels: 16}
train:
  epochs: 1
  warmup_steps: 2
  time_budget_minutes: 0
  num_threads: 1
  log_every_steps: 1
