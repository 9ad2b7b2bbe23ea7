"""bench/experiments/resolution.py: the Hopper resolution page's tables from run folders (issue 48), hand-checked."""

from tests.conftest import load_bench, write_run_folder


def fake(folder, algo, seed, n, returns, weights=None, calibration=()):
    """Evaluations every 10k steps; weights: the config's target_atom_weights (None: not in the config)."""
    config = {"algo": algo, "env": "HopperBulletEnv-v0", "seed": seed}
    if algo != "sac":
        config["n_quantiles"] = n
    if weights:
        config["target_atom_weights"] = weights
    name = f"HopperBulletEnv-v0__{algo}__{'' if algo == 'sac' else f'N{n}__'}s{seed}"
    run = write_run_folder(folder / name, config, returns, eval_every=10_000)
    rows = "".join(f"{s},{abs(q - r)},{q - r},{q},{r},1,10\n" for s, q, r in calibration)
    (run / "calibration.csv").write_text("step,w1,mean_error,predicted_q,return_mean,return_std,episodes\n" + rows)
    return run


def test_agents_comparisons_and_the_cut(tmp_path):
    res = load_bench("experiments.resolution")
    new, n7 = tmp_path / "hopper51", tmp_path / "horizon"
    for seed in (1, 2, 3):
        fake(new, "sac_qr", seed, 51, [100.0 + seed] * 10)
        fake(new, "sac_fqf", seed, 51, [300.0] * 10, weights="width",
             calibration=[(10_000, 90, 30), (20_000, 10, 30)])
        # the N = 7 side: 200k runs; sac_qr 10 * seed to 100k, then 5000 (after the cut)
        fake(n7, "sac_qr", seed, 7, [10.0 * seed] * 10 + [5000.0] * 10)
        fake(n7, "sac_fqf", seed, 7, [40.0] * 20, calibration=[(10_000, 100, 30), (150_000, 900, 0)])  # no flag: equal
        fake(n7, "sac", seed, None, [1.0] * 20)  # sac.py: left out
    out = tmp_path / "out"
    assert res.main([str(new), "--n7", str(n7), "--out", str(out), "--reps", "50"]) == 0
    table = (out / "milestones.md").read_text()
    at_50k, at_100k = table.split("### 100k steps")
    # sac_qr N=51 (101-103) above N=7 (10-30) in every pair, at 100k too: the N = 7 runs' 5000 is past the cut
    for part in (at_50k, at_100k):
        assert ("| 1. N = 51 against N = 7, qr | sac_qr N=51 | sac_qr N=7 | 3 v 3 | 9 of 9 | 1/20 = 0.050 | "
                "1.00 [1.00, 1.00] |") in part
    assert "| 2. strategies at N = 51 | sac_qr N=51 | sac_fqf N=51 | 3 v 3 | 0 of 9 |" in at_50k
    assert "| sac_fqf equal N=7 | 3 | 1: 40.0 2: 40.0 3: 40.0 | 40.00 [40.00, 40.00] |" in at_50k
    assert "| sac |" not in table and "sac_iqn" not in table  # no runs: left out
    runs = (out / "runs.md").read_text()
    assert "| sac_qr N=7 seed 2 | 100000 |" in runs and "5000.0" not in runs
    runaway = (out / "runaway.md").read_text()
    # the 150k calibration is past the cut; 10k's +70 is the only window above +50 of the equal runs
    assert "| sac_fqf equal N=7 | 3 of 3 windows (seed 1: 10k; seed 2: 10k; seed 3: 10k), largest +70.0 |" in runaway
    assert "| sac_fqf N=51 | 3 of 6 windows (seed 1: 10k; seed 2: 10k; seed 3: 10k), largest +60.0 |" in runaway
    assert (out / "resolution.png").stat().st_size > 0


def test_only_the_new_runs_are_archived(tmp_path):
    res = load_bench("experiments.resolution")
    new, n7 = tmp_path / "hopper51", tmp_path / "horizon"
    kept = fake(new, "sac_iqn", 1, 51, [5.0] * 10)
    fake(new, "sac_qr", 1, 51, [5.0] * 6)  # 60k: short of the last milestone
    fake(n7, "sac_iqn", 1, 7, [5.0] * 20)
    archive = tmp_path / "archive"
    assert res.main([str(new), "--n7", str(n7), "--out", str(tmp_path / "out"), "--reps", "50",
                     "--archive", str(archive)]) == 0
    assert [p.name for p in archive.iterdir()] == ["hopper51"]
    assert [p.name for p in (archive / "hopper51").iterdir()] == [kept.name]


def test_a_missing_folder_is_one_error_line(tmp_path, capsys):
    res = load_bench("experiments.resolution")
    assert res.main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err == f"error: no sweep folder {str(tmp_path / 'nowhere')!r}\n"
