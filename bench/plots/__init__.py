"""The paper's figures and tables of a sweep: plot.py (the entry point) reads with runs.py, computes with
stats.py, draws with figures.py and writes with tables.py."""
