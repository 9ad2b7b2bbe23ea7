"""The baselines against SB3's own TD3 and SAC (bench/peers/sb3_peer.py's runs): rliable's IQM per agent and
P(ours > SB3's), from a folder of run folders (issue 25 item 2).

    python bench/peers/peer_table.py runs/baselines_pendulum [--last-evals 5] [--out docs/figures/baselines]

A run's score is the mean of its last --last-evals evaluations (the sweep's scoring, bench/plots/runs.py);
each agent's IQM with its stratified bootstrap 95% CI, and P(X > Y) with its CI, for td3 against
sb3_td3 and sac against sb3_sac, per environment (bench/plots/stats.py's seeded bootstrap). Prints a
Markdown table; --out also writes it as peers.md and peers.csv.
"""

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, str(ROOT))
from bench.plots.stats import improvement_estimates, iqm_estimates  # noqa: E402

PAIRS = [("td3", "sb3_td3"), ("sac", "sb3_sac")]


def scores(folder: Path, last_evals: int) -> dict:
    """{(env, algo): [(seed, score, final), ...]} of the finished runs (summary.json) in folder."""
    found = defaultdict(list)
    for run in sorted(folder.iterdir()):
        if not (run / "summary.json").exists():
            continue
        config = json.loads((run / "config.json").read_text())
        with open(run / "eval.csv", newline="") as f:
            returns = [float(row[1]) for row in list(csv.reader(f))[1:] if row]
        found[config["env"], config["algo"]].append((config["seed"], float(np.mean(returns[-last_evals:])), returns[-1]))
    return found


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("folder", type=Path)
    p.add_argument("--last-evals", type=int, default=5)
    p.add_argument("--reps", type=int, default=2000)
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    found = scores(args.folder, args.last_evals)
    rows = []
    for env in sorted({env for env, _ in found}):
        for ours, peer in PAIRS:
            if (env, ours) not in found or (env, peer) not in found:
                continue
            x = np.array([[s] for _, s, _ in found[env, ours]])
            y = np.array([[s] for _, s, _ in found[env, peer]])
            iqm = iqm_estimates({ours: x, peer: y}, args.reps)
            p_x = improvement_estimates({"p": (x, y)}, args.reps)["p"]
            for algo in (ours, peer):
                runs = found[env, algo]
                rows.append([env, algo, len(runs), " ".join(f"{s:.1f}" for _, s, _ in runs),
                             " ".join(f"{f:.1f}" for _, _, f in runs), f"{iqm[algo][0]:.1f} [{iqm[algo][1]:.1f}, {iqm[algo][2]:.1f}]",
                             f"{p_x[0]:.2f} [{p_x[1]:.2f}, {p_x[2]:.2f}]" if algo == ours else ""])
    header = ["env", "agent", "seeds", f"scores (mean of last {args.last_evals})", "final evaluations",
              "IQM [95% CI]", f"P(ours > SB3's) [95% CI]"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    print("\n".join(lines))
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "peers.md").write_text("\n".join(lines) + "\n")
        with open(args.out / "peers.csv", "w", newline="") as f:
            csv.writer(f).writerows([header, *rows])


if __name__ == "__main__":
    main()
