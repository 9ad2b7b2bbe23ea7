"""Single experiments, one script each: risk_choice.py, fraction_variance.py, same_outputs.py, quantile_gap.py,
critic_spread.py, pendulum_stability.py."""
