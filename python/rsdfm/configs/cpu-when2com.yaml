# Baseline When2com on the cpu model (same encoder, GBG, heads, data and training; rsdfm.baselines.when2com):
# a 32-float query and a 1024-float key per UAV, then full maps from the peers whose weight passes 0.2.
base: cpu
model:
  collaboration: {method: when2com, query_size: 32, key_size: 1024, threshold: 0.2}
