"""Training and evaluation of RS-DFM (`rsdfm train`, `rsdfm eval`)."""
