# Ablation "GBG ✓, HLFDC ✗": the cpu model exchanging its full BEV features (transmission ratio 1).
base: cpu
model:
  collaboration: {hlfdc: {enabled: false}}
