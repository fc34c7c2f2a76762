# Baseline V2VNet on the cpu model (same encoder, GBG, heads, data and training; rsdfm.baselines.v2vnet):
# 2 rounds of full-map message passing, so 2 × the full f32 BEV on every link per frame.
base: cpu
model:
  collaboration: {method: v2vnet, rounds: 2}
