# Resume configuration of the shipped run: `rsdfm train --config cpu-extended --resume` continues a run of
# `cpu` to 70 min of step time in total (the cosine schedule restarts from where the longer budget puts it).
base: cpu
train: {time_budget_minutes: 70, val_every_epochs: 10}
