"""bench/experiments/horizon.py (issue 38) on fake sweep folders: the score at each milestone, read off
runs that have grown to different lengths, the pairs, and the runaway count per milestone."""

import csv
import json

import numpy as np

from tests.conftest import load_bench, write_run_folder


def fake_run(folder, algo, seed, returns, q_means=()):
    """A run of evaluations every 10k steps (returns) and a mean predicted quantile logged at the given
    (step, value) pairs."""
    return write_run_folder(folder / f"HopperBulletEnv-v0__{algo}__N7__s{seed}",
                            {"algo": algo, "env": "HopperBulletEnv-v0", "seed": seed, "n_quantiles": 7},
                            returns, eval_every=10_000, scalars={"values/q_mean": q_means})


def test_milestones_and_runaways(tmp_path):
    horizon = load_bench("experiments.horizon")
    # evaluations every 10k: the score at M is the mean of the last 5 at or before M
    steps, returns = np.arange(10_000, 110_001, 10_000), np.arange(1.0, 12.0)
    assert horizon.score_at(steps, returns, 50_000) == 3.0  # 1..5
    assert horizon.score_at(steps, returns, 100_000) == 8.0  # 6..10
    assert horizon.score_at(steps, returns, 150_000) is None  # not reached
    main, width = tmp_path / "horizon", tmp_path / "horizon_width"
    fake_run(main, "sac_qr", 1, [100] * 10)  # 100k steps
    fake_run(main, "sac_qr", 2, [200] * 10)
    # seed 1 runs away between 40k and 50k (mean quantile 150 > 120), seed 2 only after 50k
    fake_run(main, "sac_fqf", 1, [10] * 10, q_means=[(45_000, 150.0), (95_000, 100.0)])
    fake_run(main, "sac_fqf", 2, [20] * 5, q_means=[(45_000, 80.0)])  # 50k steps only
    fake_run(width, "sac_fqf", 1, [300] * 10)
    out = tmp_path / "out"
    assert horizon.main([str(main), str(width), "--out", str(out), "--milestones", "50000", "100000", "--reps", "50"]) == 0
    with open(out / "milestones.csv") as f:
        rows = [(r["milestone"], r["agent"], r["seed"], r["score"]) for r in csv.DictReader(f)]
    assert ("50000", "sac_fqf", "2", "20.0000") in rows and ("100000", "sac_fqf", "2", "20.0000") not in rows
    assert ("100000", "sac_fqf [horizon_width]", "1", "300.0000") in rows
    table = (out / "milestones.md").read_text()
    assert "| sac_qr | 2 | 1: 100.0 2: 200.0 |" in table
    # P(sac_qr > sac_fqf): every pair won
    assert "| sac_qr | 1.00 [" in table
    mechanisms = (out / "mechanisms.md").read_text()
    assert "| sac_fqf | 1 of 2 (seeds 1) | 0 of 1 |" in mechanisms, mechanisms
    assert (out / "curves.png").stat().st_size > 0
    assert horizon.main([str(tmp_path / "nothing"), "--out", str(out)]) == 2
