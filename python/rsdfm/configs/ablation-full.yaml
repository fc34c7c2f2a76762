# Round-2 ablation pair (45 min of step time each, trained side by side): full-BEV exchange
# (transmission ratio 1), the partner of ablation-ego-col.
base: cpu-no-hlfdc
train: {time_budget_minutes: 45, val_every_epochs: 100, num_threads: 1}
