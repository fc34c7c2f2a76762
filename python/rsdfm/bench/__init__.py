"""Benchmarks: each prints ratios against baselines measured in the same run (DESIGN.md §8)."""
