"""Evaluation: multi-seed scoring and statistics, open-loop and temporal metrics, plots."""
