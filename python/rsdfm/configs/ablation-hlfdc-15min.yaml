# Short same-budget pair for the HLFDC ablation: the cpu model (HLFDC M = 4) for 15 min of step time.
base: cpu
train: {time_budget_minutes: 15, val_every_epochs: 100}
