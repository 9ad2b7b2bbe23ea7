"""The paper's Ant figures at 100k steps (issue 47): all ten agents, TD3 beside SAC, from their runs.

    python bench/experiments/ant100k.py runs/ant100k runs/ant100k_equal --out docs/figures/ant100k \
        [--archive docs/figures/ant100k/archive] [--milestones 50000 100000]

The first folder holds each script at its defaults (FQF with width-weighted target atoms), the
second the FQF scripts with `--target-atom-weights equal`, named "sac_fqf equal" and "td3_fqf equal".
The archive's folders (docs/figures/ant100k/archive/ant100k, .../ant100k_equal) read as the runs do,
so the page is drawn from the archive alone. A score at milestone M is the mean of the last 5
evaluations at or before M (horizon.py's score_at). Writes into --out:

- runs.md: per run, its score and wall time at each milestone, its final and best evaluation;
- milestones.md / .csv: per milestone, each agent's scores and their mean (rliable's IQM, named the
  mean for fewer than 4 runs) with its stratified bootstrap 95% interval, and the page's decided
  comparisons (COMPARISONS), each pair's P(X > Y) with its interval, the pairs won, the exact
  one-sided rank test's p and what the page's rule reads off it (apart: X above Y in every pair;
  level: the interval holds 0.5; else not told apart);
- runaway.md: per run, each 10k window's one calibration (the critic's Q, the mean discounted return
  of its rollouts, the bias between them), and per agent and milestone the windows whose bias is
  above +50 (RUNAWAY_BIAS), of all its windows up to the milestone, with the largest bias;
- strategies.png: per actor (SAC, TD3) the evaluation return of its five agents over the steps,
  the mean over seeds with the band from the lowest to the highest (the paper's main Ant figure);
- td3_vs_sac.png: per strategy, SAC beside TD3 (the paper's second Ant figure).
--archive keeps every run that has reached the last milestone, as horizon.py --archive does, and the
model.pt of its seed PICTURE_SEED runs (about 1 MB each), from which the page's distribution pictures
are drawn (bench/experiments/quantile_functions.py reads the archived folder as a run's).
"""

import argparse
import csv
import shutil
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, str(ROOT))
from bench.experiments.horizon import archive_run, fmt, per_step, read_scalars, score_at, wall_times  # noqa: E402
from bench.experiments.quantile_gap import RUNAWAY_BIAS, pairs_won, rank_test  # noqa: E402
from bench.plots.runs import load_runs  # noqa: E402
from bench.plots.stats import aggregate_name, improvement_estimates, iqm_estimates  # noqa: E402

MILESTONES = [50_000, 100_000]
WINDOW = 10_000  # one calibration per window, at its end
FULL_PAIRS = 9  # 3 seeds against 3: the design's rule is for these
ACTORS = ("sac", "td3")
STRATEGIES = ("qr", "iqn", "fqf", "fqf equal", None)  # None: the expected-value baseline
PICTURE_SEED = 1  # the distribution pictures are of one seed per agent (as docs/features.md's): its model is kept


def agent(actor: str, strategy) -> str:
    """'sac', 'td3_qr', 'sac_fqf equal'."""
    return actor if strategy is None else f"{actor}_{strategy}"


def comparisons() -> list:
    """The page's decided comparisons, (question, X, Y) for 'X above Y', in the page's order."""
    out = []
    for actor in ACTORS:  # 1. the strategies per actor
        a = lambda s: agent(actor, s)  # noqa: E731
        out += [(f"1. strategies, {actor}", a(x), a(y)) for x, y in (("qr", "iqn"), ("qr", "fqf"), ("iqn", "fqf"))]
    out += [(f"2. width against equal, {actor}", agent(actor, "fqf"), agent(actor, "fqf equal")) for actor in ACTORS]
    out += [(f"3. against the expected-value {actor}", agent(actor, s), actor)
            for actor in ACTORS for s in STRATEGIES if s is not None]
    out += [("4. SAC against TD3", agent("sac", s), agent("td3", s)) for s in STRATEGIES]
    return out


COMPARISONS = comparisons()


def reading(won: float, pairs: int, poi) -> str:
    """The page's rule for one pair: apart (every pair won, either way), level (the interval holds 0.5),
    else not told apart; decided at 3 runs against 3 (9 pairs), read as too few below."""
    if pairs < FULL_PAIRS:
        return f"too few runs: the rule reads {FULL_PAIRS} pairs"
    if won == pairs:
        return "apart: X above Y in every pair"
    if won == 0:
        return "apart: Y above X in every pair"
    return "level: the interval holds 0.5" if poi[1] <= 0.5 <= poi[2] else "not told apart"


def load_agents(dirs: list) -> dict:
    """{agent: [RunResult by seed]}: the first folder's runs by their algo, the others' FQF runs as 'X equal'."""
    agents = defaultdict(list)
    for k, folder in enumerate(dirs):
        for run in load_runs(folder):
            if len(run.steps):
                agents[run.algo if k == 0 else f"{run.algo} equal"].append(run)
    for runs in agents.values():
        runs.sort(key=lambda r: r.seed)
    return dict(agents)


def calibrations(run) -> list:
    """[(step, predicted Q, mean return, bias)] of the run's calibration.csv, at multiples of WINDOW."""
    path = run.path / "calibration.csv"
    if not path.exists():
        return []
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return [(int(r["step"]), float(r["predicted_q"]), float(r["return_mean"]), float(r["mean_error"]))
            for r in rows if int(r["step"]) % WINDOW == 0]


def runaway_cell(runs: list, milestone: int) -> str:
    """'3 of 30 windows (seed 2: 60k, 70k; seed 3: 90k), largest +84.1', over the windows up to the milestone."""
    per_run = [(r.seed, [c for c in calibrations(r) if c[0] <= milestone]) for r in runs]
    biases = [c[3] for _, cals in per_run for c in cals]
    if not biases:
        return ""
    fired = [f"seed {seed}: " + ", ".join(f"{c[0] // 1000}k" for c in cals if c[3] > RUNAWAY_BIAS)
             for seed, cals in per_run if any(c[3] > RUNAWAY_BIAS for c in cals)]
    named = f" ({'; '.join(fired)})" if fired else ""
    return f"{sum(b > RUNAWAY_BIAS for b in biases)} of {len(biases)} windows{named}, largest {max(biases):+.1f}"


def curves(runs: list):
    return per_step([(r.steps, r.returns) for r in runs])


def plot_band(ax, runs: list, label: str):
    """The runs' mean evaluation return over the steps, the band from the lowest to the highest."""
    steps, mean, low, high = curves(runs)
    line, = ax.plot(steps, mean, lw=1.2, label=f"{label} ({len(runs)})")
    ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.15, lw=0)


def draw(agents: dict, out: Path, milestones: list):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.experiments.horizon import milestone_axis

    last = max(int(r.steps.max()) for runs in agents.values() for r in runs)
    label = lambda s: "expected value" if s is None else s  # noqa: E731
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
    for ax, actor in zip(axes, ACTORS):
        for strategy in STRATEGIES:
            runs = agents.get(agent(actor, strategy))
            if runs:
                plot_band(ax, runs, label(strategy))
        ax.set_title(f"{actor.upper()}: the fraction strategies, AntBulletEnv-v0, N = 7")
        milestone_axis(ax, milestones, last)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="upper left")
    axes[0].set_ylabel("evaluation return")
    fig.suptitle("The mean over seeds, the band from the lowest to the highest", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "strategies.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, len(STRATEGIES), figsize=(4 * len(STRATEGIES), 3.8), sharey=True)
    for ax, strategy in zip(axes, STRATEGIES):
        for actor in ACTORS:
            runs = agents.get(agent(actor, strategy))
            if runs:
                plot_band(ax, runs, agent(actor, strategy))
        ax.set_title(label(strategy))
        milestone_axis(ax, milestones, last)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="upper left")
    axes[0].set_ylabel("evaluation return")
    fig.suptitle("TD3 beside SAC per strategy, AntBulletEnv-v0, N = 7 (mean over seeds, band: lowest to highest)")
    fig.tight_layout()
    fig.savefig(out / "td3_vs_sac.png", dpi=110)
    plt.close(fig)


def write_tables(agents: dict, names: list, comparisons: list, milestones: list, out: Path, reps: int) -> list:
    """runs.md, milestones.md / .csv and runaway.md of the agents (in the order of names) into out, with
    the decided comparisons [(question, X, Y)] whose agents both have runs; returns milestones.md's lines."""
    runs_md = ["| run | steps | " + " | ".join(f"score at {m // 1000}k (wall time)" for m in milestones)
               + " | final | best (its step) |", "|---|---|" + "---|" * (len(milestones) + 2)]
    for name in names:
        for r in agents[name]:
            walls, cells = wall_times(r.path), []
            for m in milestones:
                s = score_at(r.steps, r.returns, m)
                cells.append("" if s is None else f"{s:.1f} ({walls[m]:.0f} s)" if m in walls else f"{s:.1f}")
            best = int(np.argmax(r.returns))
            runs_md.append(f"| {name} seed {r.seed} | {int(r.steps.max())} | " + " | ".join(cells)
                           + f" | {r.returns[-1]:.1f} | {r.returns[best]:.1f} ({int(r.steps[best])}) |")
    (out / "runs.md").write_text("\n".join(runs_md) + "\n")

    lines, csv_rows = [], [["milestone", "agent", "seed", "score"]]
    for m in milestones:
        scores = {}
        for name in names:
            found = {r.seed: score_at(r.steps, r.returns, m) for r in agents[name]}
            found = {seed: s for seed, s in found.items() if s is not None}
            if found:
                scores[name] = found
                csv_rows += [[m, name, seed, f"{s:.4f}"] for seed, s in found.items()]
        if not scores:
            continue
        arrays = {name: np.array(list(s.values())).reshape(-1, 1) for name, s in scores.items()}
        agg = aggregate_name(min(len(s) for s in scores.values()))
        means = iqm_estimates(arrays, reps)
        lines += [f"### {m // 1000}k steps", "", f"| agent | runs | scores (seed: score) | {agg} [95% CI] |",
                  "|---|---|---|---|"]
        lines += [f"| {name} | {len(s)} | {' '.join(f'{seed}: {v:.1f}' for seed, v in s.items())} | {fmt(means[name])} |"
                  for name, s in scores.items()]
        decided = [(q, x, y) for q, x, y in comparisons if x in arrays and y in arrays]
        if decided:
            poi = improvement_estimates({f"{x} > {y}": (arrays[x], arrays[y]) for _, x, y in decided}, reps)
            lines += ["", "Decided comparisons (X above Y?):", "",
                      f"| question | X | Y | runs | pairs won | one-sided rank p | P(X > Y) [95% CI] | {agg} difference | reading |",
                      "|---|---|---|---|---|---|---|---|---|"]
            for q, x, y in decided:
                a, b = arrays[x][:, 0], arrays[y][:, 0]
                won, count_total = pairs_won(a, b), rank_test(a, b, "above")
                est = poi[f"{x} > {y}"]
                lines.append(f"| {q} | {x} | {y} | {a.size} v {b.size} | {won:g} of {a.size * b.size} | "
                             f"{count_total[0]}/{count_total[1]} = {count_total[0] / count_total[1]:.3f} | {fmt(est)} | "
                             f"{means[x][0] - means[y][0]:.1f} | {reading(won, a.size * b.size, est)} |")
        lines.append("")
    (out / "milestones.md").write_text("\n".join(lines) + "\n")
    with open(out / "milestones.csv", "w") as f:
        f.write("\n".join(",".join(map(str, row)) for row in csv_rows) + "\n")

    run_lines = ["| run | step | critic's Q | mean return of its rollouts | bias |", "|---|---|---|---|---|"]
    for name in names:
        for r in agents[name]:
            run_lines += [f"| {name} seed {r.seed} | {step // 1000}k | {q:.1f} | {ret:.1f} | {bias:+.1f} |"
                          for step, q, ret, bias in calibrations(r)]
    count_lines = ["| agent | " + " | ".join(f"up to {m // 1000}k" for m in milestones) + " |",
                   "|---|" + "---|" * len(milestones)]
    count_lines += [f"| {name} | " + " | ".join(runaway_cell(agents[name], m) for m in milestones) + " |"
                    for name in names]
    (out / "runaway.md").write_text(
        f"Windows of {WINDOW // 1000}k steps whose one calibration (at the window's end) has a bias above "
        f"+{RUNAWAY_BIAS:g} (the critic's Q minus the mean discounted return of its rollouts), of all the "
        "windows of the agent's runs up to the milestone:\n\n" + "\n".join(count_lines)
        + "\n\nEvery calibration:\n\n" + "\n".join(run_lines) + "\n")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dirs", nargs="+", type=Path, help="the defaults' folder, then the equal-weight FQF runs' folder")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--milestones", type=int, nargs="+", default=MILESTONES)
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (default: 2000, as --plot)")
    p.add_argument("--archive", type=Path, help="keep every run that has reached the last milestone here")
    args = p.parse_args(argv)
    for folder in args.dirs:
        if not folder.is_dir():
            print(f"error: no sweep folder {str(folder)!r}", file=sys.stderr)
            return 2
    args.out.mkdir(parents=True, exist_ok=True)
    agents = load_agents(args.dirs)
    if not agents:
        print(f"error: no run with an evaluation in {' '.join(map(str, args.dirs))}", file=sys.stderr)
        return 2
    names = [n for n in (agent(a, s) for a in ACTORS for s in STRATEGIES) if n in agents]

    lines = write_tables(agents, names, COMPARISONS, args.milestones, args.out, args.reps)
    draw(agents, args.out, args.milestones)

    if args.archive:
        kept = 0
        for k, folder in enumerate(args.dirs):
            for name in names:
                for r in agents[name]:
                    if r.path.parent == folder and r.steps.max() >= args.milestones[-1]:
                        archive_run(r.path, read_scalars(r.path), args.archive / folder.name)
                        if r.seed == PICTURE_SEED and (r.path / "model.pt").exists():
                            shutil.copy2(r.path / "model.pt", args.archive / folder.name / r.path.name / "model.pt")
                        kept += 1
        print(f"archived {kept} run(s) at {args.milestones[-1]} steps into {args.archive}")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
