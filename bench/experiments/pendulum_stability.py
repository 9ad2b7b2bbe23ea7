"""How often a run collapses on Pendulum-v1 (issue 30, item 5): per run its last evaluation and how
many of K deterministic episodes of its final model lose the swing-up.

    python bench/experiments/pendulum_stability.py runs/pendulum_fqf_stability [--out FIGDIR] [--episodes 20]

Reads every finished run folder (summary.json) directly under DIR whose environment is Pendulum-v1.
Per run: the last evaluation of eval.csv (its step and mean return), whether it is below
COLLAPSED (-300), and K deterministic episodes of model.pt (algos/evaluate.py's own episodes: one
reset with the run's seed + 10000, then unseeded resets; `python algos/evaluate.py RUN --episodes K`
prints the same returns), of which those below LOST (-600) lost the swing-up: a swung-up episode
from the bottom costs about -350 at worst, one that never balances -1000 or less.

Writes into FIGDIR (default DIR/plots/): pendulum_stability.csv (one row per run, the K returns)
and pendulum_stability.md (per algorithm: each seed's last evaluation and lost episodes, the runs
below -300, the lost episodes of all).
"""

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, str(ROOT))
from bench.paths import load_algo  # noqa: E402
from bench.plots.tables import write_csv  # noqa: E402

TASK = "Pendulum-v1"
COLLAPSED = -300.0  # a run whose last evaluation is below this has collapsed (issue 30's threshold)
LOST = -600.0  # an episode below this lost the swing-up


def finished_runs(root: Path) -> list:
    """(run folder, config) of every finished Pendulum-v1 run directly under root, by algo and seed."""
    runs = []
    for summary in sorted(root.glob("*/summary.json")):
        config = json.loads((summary.parent / "config.json").read_text())
        if config.get("env") == TASK:
            runs.append((summary.parent, config))
    return sorted(runs, key=lambda rc: (rc[1]["algo"], rc[1]["seed"]))


def last_evaluation(run_dir: Path) -> tuple:
    with open(run_dir / "eval.csv", newline="") as f:
        row = list(csv.DictReader(f))[-1]
    return int(row["step"]), float(row["mean_return"])


def episode_returns(evaluate, run_dir: Path, config: dict, episodes: int) -> list:
    """The returns of `episodes` deterministic episodes of the run's final actor, as evaluate.py's."""
    import torch

    model = evaluate.load_model(run_dir / "model.pt")
    actor = evaluate.load_script(model["algo"]).Actor(model["obs_dim"], model["act_dim"], model["hidden_dim"])
    actor.load_state_dict(model["actor"])
    actor.eval()
    env = evaluate.make_env(config["env"], None, config)
    return [total for total, _ in evaluate.run_episodes(actor, env, episodes, int(config["seed"]), torch.device("cpu"))]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("root", type=Path, help="a sweep folder of Pendulum-v1 runs")
    p.add_argument("--out", type=Path, help="where the table goes (default: ROOT/plots)")
    p.add_argument("--episodes", type=int, default=20, help="deterministic episodes per final model (default: 20)")
    args = p.parse_args(argv)
    runs = finished_runs(args.root)
    if not runs:
        print(f"error: no finished {TASK} run in {args.root}", file=sys.stderr)
        return 2
    evaluate = load_algo("evaluate")
    rows = []
    for run_dir, config in runs:
        step, last = last_evaluation(run_dir)
        returns = episode_returns(evaluate, run_dir, config, args.episodes)
        rows.append({"run": run_dir.name, "algo": config["algo"], "seed": config["seed"], "last_step": step,
                     "last_eval": round(last, 1), "collapsed": last < COLLAPSED,
                     "lost": sum(r < LOST for r in returns), "returns": " ".join(f"{r:.1f}" for r in returns)})
    out = args.out or args.root / "plots"
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "pendulum_stability.csv", rows)
    by_algo = defaultdict(list)
    for row in rows:
        by_algo[row["algo"]].append(row)
    lines = [f"| algo | runs | last evaluation per seed (seed: return) | runs below {COLLAPSED:g} | "
             f"episodes below {LOST:g} per seed (of {args.episodes}) | episodes below {LOST:g}, all runs |",
             "|---|---|---|---|---|---|"]
    for algo, group in by_algo.items():
        lasts = " ".join(f"{r['seed']}: {r['last_eval']}" for r in group)
        lost = " ".join(f"{r['seed']}: {r['lost']}" for r in group)
        lines.append(f"| {algo} | {len(group)} | {lasts} | {sum(r['collapsed'] for r in group)} | {lost} | "
                     f"{sum(r['lost'] for r in group)} of {args.episodes * len(group)} |")
    (out / "pendulum_stability.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
