# Ablation "GBG ✗, HLFDC ✗": plain LSS depth and full-feature exchange.
base: cpu-lss
model:
  collaboration: {hlfdc: {enabled: false}}
