"""Evaluation layer: baselines, metrics, statistics, report tables and figures."""
