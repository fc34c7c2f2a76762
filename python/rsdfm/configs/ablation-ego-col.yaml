# Round-2 ablation pair (45 min of step time each, trained side by side): the cpu model with the ego
# fusing its own decoupled F_col (collaboration.hlfdc.ego_candidate: col) instead of its F_bev. Its partner is
# ablation-full (the same budget, full-BEV exchange).
base: cpu
model:
  collaboration: {hlfdc: {ego_candidate: col}}
train: {time_budget_minutes: 45, val_every_epochs: 100, num_threads: 1}
