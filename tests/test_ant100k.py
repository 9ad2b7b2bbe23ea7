"""bench/experiments/ant100k.py: the Ant page's tables from run folders (issue 47), hand-checked."""

import json

from tests.conftest import load_bench, write_run_folder


def fake(folder, algo, seed, returns, calibration=()):
    """Evaluations every 10k steps; calibration rows (step, predicted Q, mean return)."""
    config = {"algo": algo, "env": "AntBulletEnv-v0", "seed": seed}
    if algo not in ("sac", "td3"):
        config["n_quantiles"] = 7
    name = f"AntBulletEnv-v0__{algo}__{'N7__' if 'n_quantiles' in config else ''}s{seed}"
    run = write_run_folder(folder / name, config, returns, eval_every=10_000)
    rows = "".join(f"{s},{abs(q - r)},{q - r},{q},{r},1,10\n" for s, q, r in calibration)
    (run / "calibration.csv").write_text("step,w1,mean_error,predicted_q,return_mean,return_std,episodes\n" + rows)
    return run


def test_tables(tmp_path):
    ant = load_bench("experiments.ant100k")
    main, equal = tmp_path / "ant100k", tmp_path / "ant100k_equal"
    for seed in (1, 2, 3):
        # sac_qr scores 100 + seed at 50k (evaluations 1-5 all that value), td3_qr 10 * seed
        fake(main, "sac_qr", seed, [100.0 + seed] * 10)
        fake(main, "td3_qr", seed, [10.0 * seed] * 5 + [200.0 + seed] * 5)
        fake(main, "sac_fqf", seed, [50.0] * 10,
             calibration=[(10_000, 40, 30), (20_000, 100, 30), (25_000, 999, 0), (60_000, 90, 80)])
        fake(equal, "sac_fqf", seed, [40.0 + seed] * 10, calibration=[(10_000, 10, 30)])
    out = tmp_path / "out"
    assert ant.main([str(main), str(equal), "--out", str(out), "--reps", "50"]) == 0
    table = (out / "milestones.md").read_text()
    at_50k, at_100k = table.split("### 100k steps")
    assert "| agent | runs | scores (seed: score) | mean [95% CI] |" in at_50k  # 3 runs: their mean
    assert "| sac_fqf equal | 3 | 1: 41.0 2: 42.0 3: 43.0 | 42.00 [41.00, " in at_50k
    # sac_qr (101, 102, 103) above td3_qr (10, 20, 30) in 9 of 9 pairs: of C(6, 3) = 20 splits only the observed
    assert ("| 4. SAC against TD3 | sac_qr | td3_qr | 3 v 3 | 9 of 9 | 1/20 = 0.050 | 1.00 [1.00, 1.00] | 82.0 | "
            "apart: X above Y in every pair |") in at_50k
    # at 100k td3_qr (201-203) is above sac_qr (101-103) in every pair: apart the other way
    assert "| 4. SAC against TD3 | sac_qr | td3_qr | 3 v 3 | 0 of 9 | 20/20 = 1.000 |" in at_100k
    assert "apart: Y above X in every pair |" in at_100k
    # width (50) above equal (41-43) in every pair
    assert "| 2. width against equal, sac | sac_fqf | sac_fqf equal | 3 v 3 | 9 of 9 |" in at_50k
    # the comparisons without runs (td3_iqn, sac.py, ...) are left out
    assert "td3_iqn" not in table and "| sac |" not in table
    runaway = (out / "runaway.md").read_text()
    # windows at multiples of 10k only (25k is not one); bias 70 at 20k in each seed; 60k adds +10
    assert "| sac_fqf | 3 of 6 windows (seed 1: 20k; seed 2: 20k; seed 3: 20k), largest +70.0 | 3 of 9 windows" in runaway
    assert ant.reading(1, 1, (1.0, 1.0, 1.0)) == "too few runs: the rule reads 9 pairs"  # 1 against 1: no reading
    assert "| sac_fqf equal | 0 of 3 windows, largest -20.0 | 0 of 3 windows, largest -20.0 |" in runaway
    assert "| sac_fqf seed 1 | 20k | 100.0 | 30.0 | +70.0 |" in runaway
    runs = (out / "runs.md").read_text()
    assert "| td3_qr seed 2 | 100000 | 20.0 (4 s) | 202.0 (9 s) | 202.0 | 202.0 (60000) |" in runs
    assert (out / "strategies.png").stat().st_size > 0 and (out / "td3_vs_sac.png").stat().st_size > 0


def test_the_archive_reads_back_as_the_runs(tmp_path):
    ant = load_bench("experiments.ant100k")
    main = tmp_path / "ant100k"
    run = fake(main, "sac_qr", 1, [5.0] * 10, calibration=[(100_000, 60, 50)])
    (run / "config.json").write_text(json.dumps({"algo": "sac_qr", "env": "AntBulletEnv-v0", "seed": 1, "n_quantiles": 7,
                                                 "output_dir": str(tmp_path / "p" / "runs" / "ant100k")}))
    (run / "model.pt").write_bytes(b"seed 1's model")
    fake(main, "td3_qr", 1, [5.0] * 6)  # 60k: short of 100k, not archived
    two = fake(main, "sac_iqn", 2, [5.0] * 10)
    (two / "model.pt").write_bytes(b"seed 2's model")
    first, archive = tmp_path / "out", tmp_path / "archive"
    assert ant.main([str(main), "--out", str(first), "--reps", "50", "--archive", str(archive)]) == 0
    kept = archive / "ant100k"
    assert sorted(p.name for p in kept.iterdir()) == sorted([run.name, two.name])
    assert (kept / run.name / "model.pt").read_bytes() == b"seed 1's model"  # the pictures' seed: its model kept
    assert not (kept / two.name / "model.pt").exists()
    assert json.loads((kept / run.name / "config.json").read_text())["output_dir"] == "runs/ant100k"
    again = tmp_path / "again"
    assert ant.main([str(kept), "--out", str(again), "--reps", "50"]) == 0
    assert (again / "runaway.md").read_text().count("+10.0") == (first / "runaway.md").read_text().count("+10.0") == 2
