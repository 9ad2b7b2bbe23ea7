"""bench/peers/peer_table.py (the baselines against SB3's TD3 and SAC) from fake run folders, and
bench/peers/sb3_peer.py's run folder where stable-baselines3 is installed (a benchmark-only peer: it
skips, saying why, where it is not)."""

import csv
import json
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT, load_bench, write_run_folder


def fake_run(folder, algo, seed, returns):
    write_run_folder(folder / f"Pendulum-v1__{algo}__s{seed}", {"algo": algo, "env": "Pendulum-v1", "seed": seed},
                     returns, summary={})


def test_peer_table_scores_and_probability(tmp_path, capsys, monkeypatch):
    table = load_bench("peers.peer_table")
    for seed in (1, 2, 3):  # ours better than SB3's in every run: P(ours > SB3's) = 1
        fake_run(tmp_path, "sac", seed, [-1000, -300, -200 - seed, -100 - seed])
        fake_run(tmp_path, "sb3_sac", seed, [-1000, -400, -300 - seed, -250 - seed])
    fake_run(tmp_path, "td3", 1, [-500])  # no SB3 peer: not in the table
    (tmp_path / "unfinished").mkdir()
    found = table.scores(tmp_path, last_evals=2)
    assert found["Pendulum-v1", "sac"] == [(1, -151.0, -101.0), (2, -152.0, -102.0), (3, -153.0, -103.0)]
    monkeypatch.setattr(sys, "argv", ["peer_table.py", str(tmp_path), "--last-evals", "2", "--reps", "50",
                                      "--out", str(tmp_path / "out")])
    table.main()
    out = capsys.readouterr().out
    sac_row = next(line for line in out.splitlines() if "| sac |" in line)
    assert "-151.0 -152.0 -153.0" in sac_row and "1.00 [1.00, 1.00]" in sac_row
    assert "| td3 |" not in out
    assert (tmp_path / "out" / "peers.md").read_text().strip() == out.strip()


def test_sb3_peer_writes_the_scripts_run_folder(tmp_path):
    pytest.importorskip("stable_baselines3", reason="stable-baselines3 is a benchmark-only peer, not installed here")
    proc = subprocess.run([sys.executable, str(REPO_ROOT / "bench" / "peers" / "sb3_peer.py"), "--algo", "td3",
                           "--total-timesteps", "300", "--learning-starts", "100", "--eval-freq", "150",
                           "--eval-episodes", "1", "--output-dir", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    run = tmp_path / "Pendulum-v1__sb3_td3__s1"
    with open(run / "eval.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["step", "mean_return", "std_return", "wall_time"] and [int(r[0]) for r in rows[1:]] == [150, 300]
    assert json.loads((run / "config.json").read_text())["algo"] == "sb3_td3"
    assert json.loads((run / "summary.json").read_text())["final_mean_return"] == pytest.approx(float(rows[-1][1]), abs=1e-3)
