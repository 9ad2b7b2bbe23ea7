"""bench/experiments/quantile_gap.py (issue 30's ladder) on fake rung folders: the scores, the runs made
before joining their rung (marked), P(rung > sac_qr), and the policy entropy read off the alpha loss."""

import csv
import json
import math

import numpy as np
import pytest

from tests.conftest import load_bench, write_run_folder


def fake_run(folder, algo, seed, returns, alphas=(), entropy=None, calibration=None):
    """A finished run of evaluations every 1000 steps, with the alpha and the alpha loss SAC logs for a
    policy of the given entropy, -log(alpha) (-entropy - dim(A)); calibration: a calibration.csv whose
    mean_error is that at steps 45000 and 50000."""
    steps = [41_000 + 100 * k for k in range(len(alphas))]
    run = write_run_folder(folder / f"HopperBulletEnv-v0__{algo}__N7__s{seed}",
                           {"algo": algo, "env": "HopperBulletEnv-v0", "seed": seed, "n_quantiles": 7}, returns,
                           scalars={"losses/alpha": list(zip(steps, alphas)),
                                    "losses/alpha_loss": [(step, -math.log(a) * (-entropy - 3)) for step, a in zip(steps, alphas)]},
                           summary={})
    if calibration is not None:
        (run / "calibration.csv").write_text(f"step,w1,mean_error\n45000,1,{calibration}\n50000,1,{calibration}\n")
    return run


def test_the_ladder_table_and_the_entropy(tmp_path, monkeypatch):
    gap = load_bench("experiments.quantile_gap")
    # the ladder's runs made before: one row here (the repository's runs.csv grows with the ladder)
    earlier = tmp_path / "earlier.csv"
    earlier.write_text("rung,algo,seed,first_return,final_return,score,best_return,best_step,wall_time_s\n"
                       "iqn_fixed,sac_iqn,2,30.5,500.0,400.0,900.0,30000,1800\n")
    monkeypatch.setattr(gap, "LADDER_RUNS", [str(earlier)])
    runs = tmp_path / "runs"
    # sac_qr seeds 4 and 5 made here; seeds 1-3 join from docs/figures/hopper50k_lr3e-4/runs.csv
    fake_run(runs / "qr", "sac_qr", 4, [0, 0, 100, 100, 100, 100, 100], alphas=[0.1, 0.05], entropy=-1.5,
             calibration=-12.5)
    fake_run(runs / "qr", "sac_qr", 5, [0, 0, 200, 200, 200, 200, 200])
    # seed 1 of iqn_fixed is a run whose calibration read the critic off its fractions: left out
    fake_run(runs / "iqn_fixed", "sac_iqn", 1, [0, 5000, 3000, 3000, 3000, 3000, 3000], calibration=-99.0)
    assert gap.main([str(runs), "--out", str(tmp_path / "out"), "--reps", "50"]) == 0
    with open(tmp_path / "out" / "ladder.csv") as f:
        rows = {row["rung"]: row for row in csv.DictReader(f)}
    assert rows["qr"]["seeds"] == "5"
    assert rows["qr"]["scores (seed: score; * made before, reused)"] == "1: 922.9* 2: 1551.9* 3: 1019.1* 4: 100.0 5: 200.0"
    assert rows["iqn_fixed"]["scores (seed: score; * made before, reused)"] == "1: 3000.0 2: 400.0*"
    # against sac_iqn's reused 265.8, 401.0, 1264.2: 3000 above all three, 400 above one: 4 of 6 pairs
    assert rows["iqn_fixed"]["P(rung > sac_iqn) [95% CI]"].startswith("0.67 [")
    assert rows["iqn"]["P(rung > sac_iqn) [95% CI]"] == ""
    with open(tmp_path / "out" / "runs.csv") as f:  # the earlier row kept, the runs made here added
        assert [(r["rung"], r["seed"], r["score"]) for r in csv.DictReader(f)] == [
            ("iqn_fixed", "2", "400.0"), ("iqn_fixed", "1", "3000.0000"), ("qr", "4", "100.0000"), ("qr", "5", "200.0000")]
    assert rows["sac"]["scores (seed: score; * made before, reused)"] == "1: 1235.3* 2: 1031.3* 3: 941.9*"
    for name in ("ladder.md", "curves.png", "mechanisms.png", "mechanisms.md"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    entropy = gap.scalars(runs / "qr" / "HopperBulletEnv-v0__sac_qr__N7__s4")["entropy"]
    assert entropy[0].tolist() == [41_000, 41_100]
    np.testing.assert_allclose(entropy[1], [-1.5, -1.5], rtol=1e-5)  # float32 in the event file
    mechanisms = (tmp_path / "out" / "mechanisms.md").read_text()
    assert "-1.5" in mechanisms and "-12.5" in mechanisms and "-99" not in mechanisms
    # per run, each 10k window from 10k to 50k: the alpha at 41000 and 41100 in the last only
    assert "| qr seed 4 |  |  | nan nan nan 0.075 | nan nan nan -12.5 |  | no |" in mechanisms, mechanisms  # no FQF fractions
    # a runaway: the mean predicted quantile above 120, or the calibration bias above +50, over 40001-50000
    assert gap.runs_away({"values/q_mean": (np.array([45_000, 50_000]), np.array([100.0, 150.0]))}) == "yes"
    assert gap.runs_away({"values/q_mean": (np.array([30_000, 50_000]), np.array([500.0, 110.0])),
                          "calibration": (np.array([50_000]), np.array([49.0]))}) == "no"
    assert gap.runs_away({"calibration": (np.array([50_000]), np.array([51.0]))}) == "yes"
    assert gap.runs_away({}) == ""


def test_the_spread_probe_tells_the_critics_apart(capsys):
    """bench/experiments/critic_spread.py, 500 steps: a row per critic, and at step 500 the implicit
    critic at fixed fractions has the mean closer and the spread farther than sac_qr's (2.00 / 0.44
    against 0.42 / 6.11 on this project's machine)."""
    import torch

    probe, threads = load_bench("experiments.critic_spread"), torch.get_num_threads()
    torch.set_num_threads(1)  # as the command runs it: small matrices, thread hand-offs cost more than the math
    try:
        assert probe.main(["--steps", "500", "--merge-hidden-dims", ""]) == 0
    finally:
        torch.set_num_threads(threads)
    rows = [line.split(" | ") for line in capsys.readouterr().out.splitlines()[2:]]
    assert [row[0].lstrip("| ") for row in rows] == ["sac_qr", "sac_iqn --fraction-sampling fixed"]
    (qr_mean, qr_spread, _), (iqn_mean, iqn_spread, _) = [map(float, row[1].split(" / ")) for row in rows]
    assert iqn_mean < qr_mean and iqn_spread > 2 * qr_spread


def test_the_pendulum_stability_table_counts_what_evaluate_prints(tmp_path, capsys):
    """Item 5's table: each run's last evaluation, collapsed below -300, and its final model's episodes,
    the same returns as `algos/evaluate.py RUN --episodes K`, those below -600 lost."""
    from tests.conftest import TINY, load_algo

    m = load_algo("sac_qr")
    for seed in (21, 22):
        m.train(m.Args(**dict(TINY, env="Pendulum-v1", seed=seed, total_timesteps=200, eval_freq=100, output_dir=str(tmp_path), run_name=f"s{seed}")))
    (tmp_path / "not_pendulum").mkdir()  # no summary.json: not a finished run, left out
    stability = load_bench("experiments.pendulum_stability")
    assert stability.main([str(tmp_path), "--episodes", "3"]) == 0
    rows = {int(r["seed"]): r for r in csv.DictReader(open(tmp_path / "plots" / "pendulum_stability.csv"))}
    assert sorted(rows) == [21, 22]
    evaluate = load_algo("evaluate")
    for seed, row in rows.items():
        capsys.readouterr()
        assert evaluate.main([str(tmp_path / f"s{seed}"), "--episodes", "3"]) == 0
        printed = [float(line.split("return ")[1].split(",")[0]) for line in capsys.readouterr().out.splitlines()
                   if line.startswith("episode ")]
        returns = [float(r) for r in row["returns"].split()]
        np.testing.assert_allclose(returns, printed, atol=0.05)
        assert int(row["lost"]) == sum(r < -600 for r in returns)
        last = float(list(csv.DictReader(open(tmp_path / f"s{seed}" / "eval.csv")))[-1]["mean_return"])
        assert row["collapsed"] == str(last < -300) and abs(float(row["last_eval"]) - last) < 0.05
    table = (tmp_path / "plots" / "pendulum_stability.md").read_text()
    assert f"| sac_qr | 2 | 21: {float(rows[21]['last_eval'])} 22: {float(rows[22]['last_eval'])} |" in table


def test_the_rank_test_counts_every_split():
    gap = load_bench("experiments.quantile_gap")
    assert gap.pairs_won([1.0, 5.0], [2.0, 5.0]) == 1.5  # 5 > 2, and a tie counts a half
    # 2 against 2 at the bottom: of the 6 splits of {1, 2, 3, 4} only {1, 2} wins no pair
    assert gap.rank_test([1.0, 2.0], [3.0, 4.0], "below") == (1, 6)
    assert gap.rank_test([1.0, 2.0], [3.0, 4.0], "above") == (6, 6)
    assert gap.rank_test([3.0, 4.0], [1.0, 2.0], "above") == (1, 6)
    # fqf_frozen's 3 runs against iqn_fixed's 5 (the page's 3-seed reading): 4 of 15 pairs, p = 11/56
    frozen, fixed = [295.7, 493.3, 1053.4], [1017.9, 1002.6, 550.8, 1530.7, 1014.1]
    assert gap.pairs_won(frozen, fixed) == 4 and gap.rank_test(frozen, fixed, "below") == (11, 56)
