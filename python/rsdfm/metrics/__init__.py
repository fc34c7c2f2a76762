"""Evaluation metrics, numpy only: detection (nuScenes), instance segmentation (FIERY) and trajectory
prediction (FIERY / PowerBEV)."""
