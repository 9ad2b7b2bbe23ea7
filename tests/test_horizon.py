"""bench/experiments/horizon.py (issue 38) on fake sweep folders: the score at each milestone, read off
runs that have grown to different lengths, every run's score and wall time, the pairs, the page's rule,
and the runaway count per milestone."""

import csv
import json
import shutil

import numpy as np
import pytest

from tests.conftest import load_bench, read_rows, write_run_folder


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
    # 50k steps evaluated, and logged into the window it has not finished
    fake_run(main, "sac_fqf", 2, [20] * 5, q_means=[(45_000, 80.0), (55_000, 500.0)])
    iqn = fake_run(main, "sac_iqn", 1, [50] * 10)
    # its calibration bias above +50 over 90k-100k: the runaway by the calibration clause
    (iqn / "calibration.csv").write_text("step,w1,mean_error,predicted_q,return_mean,return_std,episodes\n"
                                         "50000,5,-5,95,100,1,10\n100000,60,60,160,100,1,10\n")
    fake_run(main, "sac_iqn", 2, [50] * 10)
    fake_run(width, "sac_fqf", 1, [300] * 10)
    out = tmp_path / "out"
    assert horizon.main([str(main), str(width), "--out", str(out), "--milestones", "50000", "100000", "--reps", "50",
                         "--runs", "2"]) == 0
    with open(out / "milestones.csv") as f:
        rows = [(r["milestone"], r["agent"], r["seed"], r["score"]) for r in csv.DictReader(f)]
    assert ("50000", "sac_fqf", "2", "20.0000") in rows and ("100000", "sac_fqf", "2", "20.0000") not in rows
    assert ("100000", "sac_fqf [horizon_width]", "1", "300.0000") in rows
    table = (out / "milestones.md").read_text()
    assert "| sac_qr | 2 | 1: 100.0 2: 200.0 |" in table
    # P(sac_qr > sac_fqf): every pair won
    assert "| sac_qr | 1.00 [" in table
    at_50k, at_100k = table.split("### 100k steps")
    # sac_qr (100, 200) above sac_fqf (10, 20): 4 of 4 pairs; of the C(4, 2) = 6 splits only the
    # observed one wins all 4; the IQM of two scores is their mean: 150 - 15
    assert "| sac_qr above sac_fqf | 4 of 4 | 1/6 = 0.167 | 135.0 |" in at_50k
    assert "the 50k order, that later milestones are read against: sac_qr above sac_fqf in all 4 pairs, mean difference 135.0" in at_50k
    assert "| agent | runs | scores (seed: score) | mean [95% CI] |" in at_50k  # 2 runs: rliable's IQM trims none
    # the width variant's pairs beside them: 300 above (10, 20), (100, 200) and (50, 50), 1 of C(3, 1) splits
    assert "| sac_fqf [horizon_width] above sac_fqf | 2 of 2 | 1/3 = 0.333 | 285.0 |" in at_50k
    assert "| sac_fqf [horizon_width] above sac_qr | 2 of 2 | 1/3 = 0.333 | 150.0 |" in at_50k
    assert "| sac_fqf [horizon_width] above sac_iqn | 2 of 2 | 1/3 = 0.333 | 250.0 |" in at_50k
    # at 100k only sac_fqf seed 1 (10) is there: the pairs are counted, the rule not read
    assert "| sac_qr above sac_fqf | 2 of 2 | 1/3 = 0.333 | 140.0 |" in at_100k
    assert "By the page's rule: not read yet, the set incomplete at this milestone (sac_fqf 1 of 2 runs)." in at_100k
    assert "the gap grows" not in at_100k
    # eval.csv's wall time of the fake runs is the evaluation's index: 4 s at 50k, 9 s at 100k
    runs = (out / "runs.md").read_text()
    assert "| sac_qr seed 1 | 100000 | 100.0 (4 s) | 100.0 (9 s) | 100.0 | 100.0 (10000) |" in runs
    assert "| sac_fqf seed 2 | 50000 | 20.0 (4 s) |  | 20.0 | 20.0 (10000) |" in runs
    mechanisms = (out / "mechanisms.md").read_text()
    # its part of the 60k window is left out: a window is shown once the run has passed its end
    assert "| sac_fqf seed 2 | mean predicted quantile |  |  |  |  | 80 |  |  |  |  |  |" in mechanisms, mechanisms
    either, by_bias = mechanisms.split("Of those")
    assert "| sac_fqf | 1 of 2 (seed 1) | 0 of 1 |" in either, mechanisms
    assert "| sac_iqn | 0 of 2 | 1 of 2 (seed 1) |" in either
    # sac_fqf seed 1's runaway was its quantiles alone; sac_iqn seed 1's was its calibration
    assert "| sac_fqf | 0 of 2 | 0 of 1 |" in by_bias and "| sac_iqn | 0 of 2 | 1 of 2 (seed 1) |" in by_bias
    assert (out / "curves.png").stat().st_size > 0 and (out / "mechanisms.png").stat().st_size > 0
    assert horizon.main([str(tmp_path / "nothing"), "--out", str(out)]) == 2


def test_verdict():
    verdict = load_bench("experiments.horizon").verdict
    pairs = [("sac_qr", "sac_fqf"), ("sac_qr", "sac_iqn"), ("sac_iqn", "sac_fqf")]
    holds_half = {pair: (0.6, 0.3, 0.9) for pair in pairs}
    assert verdict(holds_half, 9, 9, 500.0, 1000.0).startswith("level")
    # one interval above 0.5 and sac_qr above sac_fqf in 8 of 9 pairs: neither rule
    one_above = {**holds_half, pairs[1]: (0.9, 0.6, 1.0)}
    assert verdict(one_above, 8, 9, 500.0, 1000.0).startswith("neither")
    assert verdict(one_above, 9, 9, 500.0, 1000.0).startswith("the gap stays")
    assert verdict(one_above, 9, 9, 1500.0, 1000.0).startswith("the gap grows")
    assert verdict(one_above, 9, 9, 1500.0, None).startswith("the 50k order")


def test_archive(tmp_path):
    """A run archived at the last milestone reads back as the run itself: the same tables (its
    scalars.csv in place of its TensorBoard file); a run short of it is not archived."""
    horizon = load_bench("experiments.horizon")
    main = tmp_path / "horizon"
    # float32 values with many digits, the steps of two tags not the same
    fake_run(main, "sac_qr", 1, [100.123] * 10, q_means=[(5_000, 90.123456), (45_000, 150.987654), (95_000, 1 / 3)])
    qr2 = write_run_folder(main / "HopperBulletEnv-v0__sac_qr__N7__s2",
                           {"algo": "sac_qr", "env": "HopperBulletEnv-v0", "seed": 2, "n_quantiles": 7},
                           [200.0] * 10, eval_every=10_000,
                           scalars={"values/q_mean": [(15_000, 1e-3)], "losses/alpha": [(15_000, 0.2), (25_000, 0.7)]},
                           summary={"steps": 100_000})
    (qr2 / "calibration.csv").write_text("step,w1,mean_error,predicted_q,return_mean,return_std,episodes\n"
                                         "100000,60,60.5,160,100,1,10\n")
    fake_run(main, "sac_qr", 3, [300.0] * 5)  # 50k: short of the last milestone
    first, archive = tmp_path / "out", tmp_path / "archive"
    argv = ["--milestones", "50000", "100000", "--reps", "50"]
    assert horizon.main([str(main), "--out", str(first), "--archive", str(archive), *argv]) == 0
    kept = archive / "horizon"
    assert sorted(p.name for p in kept.iterdir()) == [f"HopperBulletEnv-v0__sac_qr__N7__s{s}" for s in (1, 2)]
    run2 = kept / "HopperBulletEnv-v0__sac_qr__N7__s2"
    assert sorted(p.name for p in run2.iterdir()) == ["calibration.csv", "config.json", "eval.csv", "machine.txt",
                                                       "scalars.csv", "summary.json"]
    assert "CPU capability" in (run2 / "machine.txt").read_text()
    assert read_rows(run2 / "scalars.csv") == [["15000", "0.0010000000474974513", "0.20000000298023224"],
                                               ["25000", "", "0.699999988079071"]]
    # the archive with the short run beside it gives the tables the runs gave
    shutil.copytree(main / "HopperBulletEnv-v0__sac_qr__N7__s3", kept / "HopperBulletEnv-v0__sac_qr__N7__s3")
    again = tmp_path / "again"
    assert horizon.main([str(kept), "--out", str(again), *argv]) == 0
    for table in ("milestones.md", "milestones.csv", "runs.md", "mechanisms.md"):
        assert (again / table).read_text() == (first / table).read_text(), table
    assert "| sac_qr seed 2 | alpha |  | 0.2 | 0.7 |" in (again / "mechanisms.md").read_text()


def test_an_iqm_of_fewer_than_4_runs_is_named_their_mean():
    from rliable import metrics

    from bench.plots.stats import aggregate_name

    three = np.array([[238.0], [868.3], [1468.9]])
    assert metrics.aggregate_iqm(three) == pytest.approx(three.mean())  # trims none: the mean
    four = np.array([[0.0], [1.0], [2.0], [100.0]])
    assert metrics.aggregate_iqm(four) == pytest.approx(1.5) != four.mean()  # trims one each end
    assert [aggregate_name(n) for n in (1, 2, 3, 4, 5)] == ["mean", "mean", "mean", "IQM", "IQM"]


def test_an_archived_run_holds_no_path_of_the_machine_that_made_it(tmp_path):
    horizon = load_bench("experiments.horizon")
    project = tmp_path / "elsewhere" / "project"
    run = write_run_folder(project / "runs" / "parts" / "p" / "HopperBulletEnv-v0__sac_qr__N7__s1",
                           {"algo": "sac_qr", "env": "HopperBulletEnv-v0", "seed": 1, "n_quantiles": 7,
                            "output_dir": str(project / "runs" / "parts" / "p")}, [1.0] * 3,
                           summary={"run_dir": str(project / "runs" / "parts" / "p" / "x")})
    (run / "run.log").write_text(f"{project}/.venv/bin/python {project}/algos/sac_qr.py --output-dir "
                                 f"{project}/runs/parts/p\nlosses/alpha /alpha 0.2\n")
    horizon.archive_run(run, {}, tmp_path / "archive")
    kept = tmp_path / "archive" / run.name
    assert json.loads((kept / "config.json").read_text())["output_dir"] == "runs/parts/p"
    assert json.loads((kept / "summary.json").read_text())["run_dir"] == "runs/parts/p/x"
    assert (kept / "run.log").read_text() == (".venv/bin/python algos/sac_qr.py --output-dir runs/parts/p\n"
                                              "losses/alpha /alpha 0.2\n")
    assert str(tmp_path) not in "".join(p.read_text() for p in kept.iterdir())
