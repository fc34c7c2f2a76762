"""Benchmarks: each prints ratios against baselines measured in the same run (docs/design.md §8)."""
