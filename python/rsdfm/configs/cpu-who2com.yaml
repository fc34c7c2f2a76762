# Baseline Who2com on the cpu model (same encoder, GBG, heads, data and training; rsdfm.baselines.who2com):
# a 32-float query and a 1024-float key per UAV, then one full map from each ego's chosen partner.
base: cpu
model:
  collaboration: {method: who2com, query_size: 32, key_size: 1024}
