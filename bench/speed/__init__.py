"""Speed: steps/s of the scripts (speed.py), and the prepared check for a GPU node (gpu_check.py)."""
