"""Stable-Baselines3's TD3 and SAC as peers of the baselines: sb3_peer.py trains them, peer_table.py compares."""
