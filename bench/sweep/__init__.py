"""Seed sweeps: the runs of a grid, their commands, run here or as one SLURM job array (sweep.py)."""
