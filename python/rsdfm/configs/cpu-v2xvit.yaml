# Baseline V2X-ViT on the cpu model (same encoder, GBG, heads, data and training; rsdfm.baselines.v2xvit):
# the full BEV to every peer (no channel compression), 3 layers of agent and 4/8/16-cell window attention.
base: cpu
model:
  collaboration: {method: v2xvit, blocks: 3, num_heads: 4, windows: [4, 8, 16], mlp_ratio: 2.0, compression: 1}
