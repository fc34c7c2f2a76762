# Depth-bin variant "height" (DHD): bins uniform in height above ground over the pooled z range.
base: cpu
model:
  gbg: {depth_bins: height}
