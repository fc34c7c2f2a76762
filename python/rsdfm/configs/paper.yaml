# The paper's setting (Implementation details): Swin-Tiny at 256×704, relative depth in (0, 1) with 100 bins,
# BEV [-75, 75]² m at 0.75 m (200×200), z in [0, 10] m, HLFDC window M = 4, C = 64, AdamW lr 2e-4, 20 epochs,
# and its three downstream tasks on the same fused BEV: detection, FIERY's instance segmentation and
# PowerBEV's prediction, which sees 3 keyframes (2 past + the present, 1 s at 2 Hz) and predicts 4 (2 s).
grid: {half_extent: 75.0, resolution: 0.75, short_half_extent: 37.5, z_min: 0.0, z_max: 10.0}
data: {past_frames: 2, future_frames: 4, segmentation_classes: [vehicle]}
model:
  channels: 64
  tasks: [det, seg, pred]
  encoder:
    image_height: 256
    image_width: 704
    embed_dim: 96
    depths: [2, 2, 6, 2]
    num_heads: [3, 6, 12, 24]
    window_size: 7
    drop_path: 0.1
    neck_stages: [1, 2, 3]
    neck_channels: 128
  gbg: {depth_bins: relative, num_bins: 100, min_depth: 1.0, max_depth: 250.0}
  collaboration: {method: rsdfm, hlfdc: {enabled: true, window: 4, num_heads: 4}}
  head: {head_channels: 64}
train:
  epochs: 20
  batch_size: 2
  lr: 2.0e-4
