# Short same-budget pair for the HLFDC ablation: full-feature exchange (ratio 1) for 15 min of step time.
base: cpu-no-hlfdc
train: {time_budget_minutes: 15, val_every_epochs: 100}
