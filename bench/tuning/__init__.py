"""Optuna studies as the paper tuned: tune.py runs them, report.py writes their tables and figures, study.py
holds what both need."""
