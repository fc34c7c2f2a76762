# Ablation "GBG ✗, HLFDC ✓": plain LSS absolute depth bins over [1, 250] m instead of the ground-bounded ones.
base: cpu
model:
  gbg: {depth_bins: absolute}
