# Baseline Where2comm on the cpu model (same encoder, GBG, heads, data and training; rsdfm.baselines.where2comm):
# each UAV sends only the cells where its own detection heatmap, Gaussian-smoothed, passes the threshold
# (a sparse map), fused per cell by attention across the agents.
base: cpu
model:
  collaboration: {method: where2comm, threshold: 0.01, smooth: true, kernel: 5, sigma: 1.0}
