# The same extension for the absolute-depth (plain LSS) ablation run.
base: cpu-lss
train: {time_budget_minutes: 70, val_every_epochs: 10}
