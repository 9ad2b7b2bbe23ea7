"""The paper's horizon (issue 38): does the SAC gap on Hopper at 50k steps survive, close or grow?

    python bench/experiments/horizon.py DIR [DIR ...] --out docs/figures/horizon [--milestones 50000 100000 150000 200000]

Each DIR is a sweep folder of benchmark.sh (runs/horizon: sac_qr, sac_iqn, sac_fqf and sac.py at their
defaults; a variant such as `sac_fqf --target-atom-weights width` in a folder of its own, named after
its folder: runs/horizon_width -> sac_fqf [horizon_width]). The runs grow in steps (`--resume` of a
finished run with a larger --total-timesteps: 50k, 100k, 150k, 200k), so a milestone is read off
each run's eval.csv as it stands: the score at milestone M is the mean of the last 5 evaluations at
or before M (the sweeps' score at M steps), for every run that has reached M. Writes into --out:

- milestones.md / .csv: per milestone and agent, every run's score (seed: score), rliable's IQM (for
  fewer than 4 runs their mean, and so named) with its stratified bootstrap 95% CI, and P(X > Y) with its CI for every pair of agents;
- runs.md: per run, the steps it has reached, its score and wall time at each milestone, its final
  and best evaluation;
- milestones.md also holds, per milestone, the comparisons the page decided before the runs (DECIDED:
  pairs won of all pairs, the exact one-sided rank test's p, the IQM difference; the width variant's
  against the three beside them, DECIDED_WIDTH) and what the page's rule reads off them (verdict):
  the strategies level, the 50k gap staying, or growing; read only where each of the three has all
  its runs (--runs) at the milestone;
- mechanisms.md: per run and 10k window, the mean predicted quantile, the calibration bias (the
  critic's Q minus the mean of its rollouts' returns), alpha, and FQF's fractions' total variation
  from equal; and per milestone the runs whose critic has run away in the 10k steps before it (the
  quantile-gap page's definition: mean predicted quantile above 120 or calibration bias above +50),
  and of those the runs by the calibration clause alone;
- curves.png: the evaluation return over the steps per agent, the mean over its seeds with the band
  from the lowest to the highest seed;
- mechanisms.png: the mean predicted quantile and the calibration bias over the steps per agent (mean
  over its seeds), the runaway thresholds dashed.
The figures draw the runs that have reached the first milestone, at each step over those that have it.

    python bench/experiments/horizon.py runs/horizon runs/horizon_width --out docs/figures/horizon \
        --archive docs/figures/horizon/archive

--archive also keeps every run that has reached the last milestone, small enough to commit, in
ARCHIVE/<sweep folder>/<run>/ (not under a folder named runs/: git ignores those): its config.json,
summary.json, run.log, eval.csv and calibration.csv, machine.txt (the CPU that archived it: the same
seed gives another run on another kind of CPU) and, for its TensorBoard file (megabytes), scalars.csv
with the scalars the mechanisms read. A finished run needs nothing else here, so a 200k run outlives
the machine that made it: copied back (`cp -r docs/figures/horizon/archive/* runs/`), the page is made
from it as from the run itself.
"""

import argparse
import csv
import re
import shutil
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, str(ROOT))
from bench.experiments.quantile_gap import RUNAWAY_BIAS, RUNAWAY_Q, pairs_won, rank_test, scalars, smooth  # noqa: E402
from bench.plots.runs import load_runs  # noqa: E402
from bench.plots.stats import aggregate_name, improvement_estimates, iqm_estimates  # noqa: E402

LAST_EVALS = 5  # the sweeps' score: the mean of the last 5 evaluations
WINDOW = 10_000  # the mechanisms' window
MILESTONES = [50_000, 100_000, 150_000, 200_000]
MECHANISMS = [("values/q_mean", "mean predicted quantile"), ("calibration", "calibration bias"),
              ("losses/alpha", "alpha"), ("values/fraction_tv_from_uniform", "FQF fractions' TV from equal")]
ARCHIVED = ("config.json", "summary.json", "run.log", "eval.csv", "calibration.csv", "machine.txt")  # small files
# the page's decided comparisons: the three fraction strategies in their 50k order, X above Y
DECIDED = [("sac_qr", "sac_fqf"), ("sac_qr", "sac_iqn"), ("sac_iqn", "sac_fqf")]
# the width variant (sac_fqf --target-atom-weights width, its own folder) against the three: decided with
# its seed 1 read; counted beside the three, outside the rule
WIDTH = "sac_fqf [horizon_width]"
DECIDED_WIDTH = [(WIDTH, "sac_fqf"), (WIDTH, "sac_qr"), (WIDTH, "sac_iqn")]
DECIDED_AGENTS = ("sac_qr", "sac_iqn", "sac_fqf")


def agent_name(algo: str, folder: Path, first: Path) -> str:
    """The algorithm, and the folder beside it for any folder but the first: sac_fqf [horizon_width]."""
    return algo if folder == first else f"{algo} [{folder.name}]"


def score_at(steps: np.ndarray, returns: np.ndarray, milestone: int):
    """The mean of the last LAST_EVALS evaluations at or before the milestone, or None before it is reached."""
    if not len(steps) or steps.max() < milestone:
        return None
    upto = returns[steps <= milestone]
    return float(upto[-LAST_EVALS:].mean())


def wall_times(run_dir: Path) -> dict:
    """{step: wall time in seconds} of eval.csv (cumulative over the resumed pieces of a run)."""
    with open(run_dir / "eval.csv") as f:
        return {int(row["step"]): float(row["wall_time"]) for row in csv.DictReader(f)}


def read_scalars(run_dir: Path) -> dict:
    """{tag: (steps, values)} of the run's TensorBoard file, or of the scalars.csv an archived run keeps
    in its place; the calibration bias from calibration.csv."""
    out = scalars(run_dir)
    archived = run_dir / "scalars.csv"
    if archived.exists():
        with open(archived) as f:
            reader = csv.DictReader(f)
            rows = list(reader)
        for tag in reader.fieldnames[1:]:  # step, then a column per tag
            logged = [(int(row["step"]), float(row[tag])) for row in rows if row[tag] != ""]
            out.setdefault(tag, (np.array([s for s, _ in logged]), np.array([v for _, v in logged])))
    return out


def machine() -> str:
    """The CPU, torch and the vector instructions its kernels use: on another CPU the same code and seed
    can give another run (this project's AVX-512 machine and its AVX2 ones do: docs/results/horizon.md)."""
    import platform

    import torch

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return f"{cpu}, torch {torch.__version__}, CPU capability {torch.backends.cpu.get_cpu_capability()}"


# a path of the machine that made a run: everything before the project's own runs/, algos/ or .venv/
MACHINE_PATH = re.compile(r"(?<![\w.])/[^\s\"',:]*?/(?=(?:runs|algos|\.venv)/)")
WITH_PATHS = ("config.json", "summary.json", "run.log")  # the files a run writes its folders into


def project_relative(text: str) -> str:
    """The text with every path of the machine that made the run made relative to its project:
    /work/hz/runs/horizon/X -> runs/horizon/X, /work/hz/.venv/bin/python -> .venv/bin/python."""
    return MACHINE_PATH.sub("", text)


def archive_run(run_dir: Path, logged: dict, into: Path):
    """The run's small files and its mechanisms' scalars (scalars.csv, a column per tag, as logged) in
    into/<run>: the float32 TensorBoard values written in full, so that they read back the same;
    config.json, summary.json and run.log with their paths relative to the project (no path of the
    machine that made it); and machine.txt, the machine archiving it, where the run has none yet
    (runs/ is this machine's)."""
    into = into / run_dir.name
    into.mkdir(parents=True, exist_ok=True)
    for name in ARCHIVED:
        if (run_dir / name).exists():
            shutil.copy2(run_dir / name, into / name)
            if name in WITH_PATHS:
                (into / name).write_text(project_relative((run_dir / name).read_text()))
    if not (into / "machine.txt").exists():
        (into / "machine.txt").write_text(f"archived on: {machine()}\n")
    tags = [tag for tag, _ in MECHANISMS if tag in logged and tag != "calibration"]
    columns = [dict(zip(*map(np.ndarray.tolist, logged[tag]))) for tag in tags]
    with open(into / "scalars.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", *tags])
        for step in sorted(set().union(*columns)):
            writer.writerow([step, *(repr(column[step]) if step in column else "" for column in columns)])


def window_means(tag_values, end: int, width: int = WINDOW):
    """The mean of a scalar over (end - width, end], or nan where it has no value there."""
    steps, values = tag_values
    inside = (steps > end - width) & (steps <= end)
    return float(values[inside].mean()) if inside.any() else float("nan")


def runaway_clauses(run_scalars: dict, milestone: int) -> tuple:
    """The quantile-gap page's two runaway clauses over the 10k steps before the milestone: (mean
    predicted quantile above RUNAWAY_Q, calibration bias above RUNAWAY_BIAS); its runaway is either."""
    q = window_means(run_scalars.get("values/q_mean", (np.array([]), np.array([]))), milestone)
    bias = window_means(run_scalars.get("calibration", (np.array([]), np.array([]))), milestone)
    return bool(not np.isnan(q) and q > RUNAWAY_Q), bool(not np.isnan(bias) and bias > RUNAWAY_BIAS)


def runaway_cell(seeds_fired: list, reached: int) -> str:
    """'2 of 3 (seeds 1, 3)', or '' for a milestone no run has reached."""
    if not reached:
        return ""
    named = f" (seed{'s' * (len(seeds_fired) > 1)} {', '.join(map(str, seeds_fired))})" if seeds_fired else ""
    return f"{len(seeds_fired)} of {reached}{named}"


def verdict(poi: dict, qr_fqf_won: float, pairs: int, gap: float, gap_50k, agg: str = "IQM") -> str:
    """The page's rule, decided before the runs, at one milestone: every P(X > Y) interval between
    sac_qr, sac_iqn and sac_fqf holds 0.5 -> level; sac_qr above sac_fqf in every pair -> the gap
    stays, or grows where its IQM difference (gap) is larger than at 50k (gap_50k; None at 50k
    itself, the order later milestones are read against); else neither."""
    if all(low <= 0.5 <= high for _, low, high in poi.values()):
        return "level: every P(X > Y) interval between the three holds 0.5, as the paper finds"
    if qr_fqf_won == pairs and gap_50k is None:
        return (f"the 50k order, that later milestones are read against: sac_qr above sac_fqf in all {pairs} "
                f"pairs, {agg} difference {gap:.1f}")
    if qr_fqf_won == pairs:
        grows = gap > gap_50k
        return (f"the gap {'grows' if grows else 'stays'}: sac_qr above sac_fqf in all {pairs} pairs, "
                f"{agg} difference {gap:.1f} ({'larger' if grows else 'not larger'} than {gap_50k:.1f} at 50k)")
    return "neither rule holds: not level, and sac_qr not above sac_fqf in every pair"


def per_step(curves: list):
    """[(steps, values)] -> (steps, mean, min, max), at each step over the curves that have it."""
    steps = np.array(sorted(set().union(*(s.tolist() for s, _ in curves))))
    table = np.full((len(curves), len(steps)), np.nan)
    for row, (s, v) in zip(table, curves):
        row[np.searchsorted(steps, s)] = v
    return steps, np.nanmean(table, 0), np.nanmin(table, 0), np.nanmax(table, 0)


def seeds(count: int) -> str:
    return f"{count} seed{'s' * (count > 1)}"


def milestone_axis(ax, milestones, last: int):
    """Steps in thousands up to the furthest step reached, the milestones dotted."""
    from matplotlib.ticker import FuncFormatter

    for milestone in milestones:
        if milestone <= last:
            ax.axvline(milestone, color="grey", lw=0.5, ls=":")
    ax.set_xlim(0, last)
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
    ax.set_xlabel("environment step")


def fmt(estimate) -> str:
    return f"{estimate[0]:.2f} [{estimate[1]:.2f}, {estimate[2]:.2f}]"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dirs", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--milestones", type=int, nargs="+", default=MILESTONES)
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (default: 2000, as --plot)")
    p.add_argument("--runs", type=int, default=3, help="the runs sac_qr, sac_iqn and sac_fqf each need at a "
                   "milestone for the page's rule to be read there (default: 3, seeds 1-3)")
    p.add_argument("--archive", type=Path, help="keep every run that has reached the last milestone here "
                   "(its small files and scalars.csv), one folder per sweep folder")
    args = p.parse_args(argv)
    for folder in args.dirs:
        if not folder.is_dir():
            print(f"error: no sweep folder {str(folder)!r}", file=sys.stderr)
            return 2
    args.out.mkdir(parents=True, exist_ok=True)

    agents, folders = defaultdict(list), {}  # name -> [RunResult], by seed; name -> its sweep folder
    for folder in args.dirs:
        for run in load_runs(folder):
            if len(run.steps):
                name = agent_name(run.algo, folder, args.dirs[0])
                agents[name].append(run)
                folders[name] = folder
    names = sorted(agents)
    for name in names:
        agents[name].sort(key=lambda r: r.seed)

    runs_md = ["| run | steps | " + " | ".join(f"score at {m // 1000}k (wall time)" for m in args.milestones)
               + " | final | best (its step) |", "|---|---|" + "---|" * (len(args.milestones) + 2)]
    for name in names:
        for r in agents[name]:
            walls, cells = wall_times(r.path), []
            for milestone in args.milestones:
                score = score_at(r.steps, r.returns, milestone)
                cells.append("" if score is None else f"{score:.1f} ({walls[milestone]:.0f} s)" if milestone in walls
                             else f"{score:.1f}")
            best = int(np.argmax(r.returns))
            runs_md.append(f"| {name} seed {r.seed} | {int(r.steps.max())} | " + " | ".join(cells)
                           + f" | {r.returns[-1]:.1f} | {r.returns[best]:.1f} ({int(r.steps[best])}) |")
    (args.out / "runs.md").write_text("\n".join(runs_md) + "\n")

    lines, csv_rows = [], [["milestone", "agent", "seed", "score"]]
    gap_50k = None
    for milestone in args.milestones:
        scores = {}
        for name in names:
            found = {r.seed: score_at(r.steps, r.returns, milestone) for r in agents[name]}
            found = {seed: s for seed, s in found.items() if s is not None}
            if found:
                scores[name] = found
                csv_rows += [[milestone, name, seed, f"{s:.4f}"] for seed, s in found.items()]
        if not scores:
            continue
        arrays = {name: np.array(list(s.values())).reshape(-1, 1) for name, s in scores.items()}
        iqm = iqm_estimates(arrays, args.reps)
        pairs = {f"{x} > {y}": (arrays[x], arrays[y]) for x in arrays for y in arrays if x != y}
        poi = improvement_estimates(pairs, args.reps) if pairs else {}
        agg = aggregate_name(min(len(s) for s in scores.values()))  # of 3 runs rliable's IQM is their mean
        lines += [f"### {milestone // 1000}k steps", "",
                  f"| agent | runs | scores (seed: score) | {agg} [95% CI] |", "|---|---|---|---|"]
        lines += [f"| {name} | {len(s)} | {' '.join(f'{seed}: {v:.1f}' for seed, v in s.items())} | {fmt(iqm[name])} |"
                  for name, s in scores.items()]
        if poi:
            lines += ["", "| P(X > Y) [95% CI] | " + " | ".join(scores) + " |", "|---|" + "---|" * len(scores)]
            lines += [f"| {x} | " + " | ".join("" if x == y else fmt(poi[f"{x} > {y}"]) for y in scores) + " |"
                      for x in scores]
        decided = [(x, y) for x, y in DECIDED + DECIDED_WIDTH if x in arrays and y in arrays]
        if decided:
            lines += ["", "Decided comparisons (X above Y):", "",
                      f"| X above Y | pairs won | one-sided rank p | {agg} difference |", "|---|---|---|---|"]
            for x, y in decided:
                count, total = rank_test(arrays[x][:, 0], arrays[y][:, 0], "above")
                lines.append(f"| {x} above {y} | {pairs_won(arrays[x][:, 0], arrays[y][:, 0]):g} of "
                             f"{arrays[x].size * arrays[y].size} | {count}/{total} = {count / total:.3f} | "
                             f"{iqm[x][0] - iqm[y][0]:.1f} |")
        short = [f"{name} {len(scores[name])} of {args.runs}" for name in DECIDED_AGENTS
                 if name in scores and len(scores[name]) < args.runs]
        three = all(pair in decided for pair in DECIDED)
        if three and short:
            lines += ["", f"By the page's rule: not read yet, the set incomplete at this milestone ({', '.join(short)} runs)."]
        elif three:
            gap = iqm["sac_qr"][0] - iqm["sac_fqf"][0]
            if milestone == MILESTONES[0] or gap_50k is not None:
                qr, fqf = arrays["sac_qr"][:, 0], arrays["sac_fqf"][:, 0]
                rule = verdict({pair: poi[f"{pair[0]} > {pair[1]}"] for pair in DECIDED},
                               pairs_won(qr, fqf), qr.size * fqf.size, gap, gap_50k, agg)
                lines += ["", f"By the page's rule: {rule}."]
            gap_50k = gap if milestone == MILESTONES[0] else gap_50k
        lines.append("")
    (args.out / "milestones.md").write_text("\n".join(lines) + "\n")
    with open(args.out / "milestones.csv", "w") as f:
        f.write("\n".join(",".join(map(str, row)) for row in csv_rows) + "\n")
    print("\n".join(lines))

    logged = {name: [read_scalars(r.path) for r in agents[name]] for name in names}
    if args.archive:
        kept = [(name, r, v) for name in names for r, v in zip(agents[name], logged[name])
                if r.steps.max() >= args.milestones[-1]]
        for name, r, v in kept:
            archive_run(r.path, v, args.archive / folders[name].name)
        print(f"archived {len(kept)} run(s) at {args.milestones[-1]} steps into {args.archive}")
    last = max((int(r.steps.max()) for name in names for r in agents[name]), default=0)
    windows = list(range(WINDOW, last + 1, WINDOW))
    mech = [f"Per run, the mean over each {WINDOW // 1000}k window ending at the step named:", "",
            "| run | quantity | " + " | ".join(f"{w // 1000}k" for w in windows) + " |",
            "|---|---|" + "---|" * len(windows)]
    for name in names:
        for run, values in zip(agents[name], logged[name]):
            for tag, label in MECHANISMS:
                if tag in values:
                    # a window is shown once the run's evaluations have passed its end (a run in progress
                    # has logged part of its next window)
                    cells = [window_means(values[tag], w) if w <= run.steps.max() else np.nan for w in windows]
                    mech.append(f"| {name} seed {run.seed} | {label} | "
                                + " | ".join("" if np.isnan(c) else f"{c:.3g}" for c in cells) + " |")
    # past 50k a healthy critic's quantiles pass 120 as the returns grow: beside the decided count, the
    # runs by the calibration clause alone (its Q above the returns measured from the same states by more than 50)
    either_rows, bias_rows = [], []
    for name in names:
        either, bias_only = [], []
        for milestone in args.milestones:
            reached = [(r, v) for r, v in zip(agents[name], logged[name]) if r.steps.max() >= milestone]
            fired = [(r.seed, runaway_clauses(v, milestone)) for r, v in reached]
            either.append(runaway_cell([seed for seed, c in fired if any(c)], len(reached)))
            bias_only.append(runaway_cell([seed for seed, c in fired if c[1]], len(reached)))
        either_rows.append(f"| {name} | " + " | ".join(either) + " |")
        bias_rows.append(f"| {name} | " + " | ".join(bias_only) + " |")
    header = ["| agent | " + " | ".join(f"{m // 1000}k" for m in args.milestones) + " |",
              "|---|" + "---|" * len(args.milestones)]
    mech += ["", "Runs whose critic ran away in the 10k steps before each milestone (mean predicted quantile "
             f"above {RUNAWAY_Q:g} or calibration bias above +{RUNAWAY_BIAS:g}):", ""] + header + either_rows
    mech += ["", f"Of those, the runs by the calibration clause alone (calibration bias above +{RUNAWAY_BIAS:g}):",
             ""] + header + bias_rows
    (args.out / "mechanisms.md").write_text("\n".join(mech) + "\n")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # the figures draw the runs that have reached the first milestone, at each step the mean over those
    # that have reached it (the runs grow in pieces: a seed still short of a milestone is left out past its step)
    drawn = {name: [k for k, r in enumerate(agents[name]) if r.steps.max() >= args.milestones[0]] for name in names}
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for k, name in enumerate(names):
        if not drawn[name]:
            continue
        steps, mean, low, high = per_step([(agents[name][i].steps, agents[name][i].returns) for i in drawn[name]])
        ax.plot(steps, mean, color=f"C{k}", lw=1.8, label=f"{name} ({seeds(len(drawn[name]))})")
        ax.fill_between(steps, low, high, color=f"C{k}", alpha=0.15, lw=0)
    milestone_axis(ax, args.milestones, last)
    ax.set(ylabel="evaluation return (5 episodes)",
           title="HopperBulletEnv-v0, N = 7: mean over seeds, band from the lowest to the highest")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "curves.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, (tag, label), threshold in zip(axes, MECHANISMS[:2], (RUNAWAY_Q, RUNAWAY_BIAS)):
        for k, name in enumerate(names):
            curves = [logged[name][i][tag] for i in drawn[name] if tag in logged[name][i] and len(logged[name][i][tag][0])]
            if not curves:
                continue
            steps, mean, _, _ = per_step(curves)
            ax.plot(steps, smooth(mean, 5) if tag != "calibration" else mean, color=f"C{k}", lw=1.5,
                    label=f"{name} ({seeds(len(curves))})")
        ax.axhline(threshold, color="grey", lw=0.8, ls="--")
        milestone_axis(ax, args.milestones, last)
        ax.set(title=label)
    axes[0].legend(fontsize=8)
    fig.suptitle("HopperBulletEnv-v0, N = 7: mean over seeds; dashed, the runaway threshold", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out / "mechanisms.png", dpi=120)
    plt.close(fig)
    return 0


if __name__ == "__main__":
    sys.exit(main())
