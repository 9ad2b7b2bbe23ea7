"""The paper's resolution figure on Hopper (issue 48): SAC's three strategies at N = 7 against N = 51.

    python bench/experiments/resolution.py runs/hopper51 [runs/hopper51_equal] \
        --n7 docs/figures/horizon/archive/horizon docs/figures/horizon/archive/horizon_width \
        --out docs/figures/hopper-resolution [--archive docs/figures/hopper-resolution/archive]

An agent is a script, its target weights and its N, read from each run's config.json: "sac_qr N=51",
"sac_fqf N=7", "sac_fqf equal N=51" (FQF with `--target-atom-weights equal`; a config without the
flag predates it, when equal was the only weighting). The folders before --n7 hold the new runs;
--n7's, read only, the N = 7 side (the horizon's archive: the same seeds, rates and protocol, its
200k runs read up to the last milestone). sac.py's runs there are left out. Every run is cut at the
last milestone, so that a run's final and best are of the steps the page compares. Writes into
--out what ant100k.py writes (runs.md, milestones.md / .csv with this page's decided comparisons,
runaway.md, by ant100k.write_tables) and resolution.png: per strategy, the curves at N = 7 and
N = 51 (the mean over seeds, the band from the lowest to the highest). --archive keeps every new
run that has reached the last milestone, in <archive>/<its folder's name>.
"""

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, str(ROOT))
from bench.experiments.ant100k import plot_band, write_tables  # noqa: E402
from bench.experiments.horizon import archive_run, milestone_axis, read_scalars  # noqa: E402
from bench.plots.runs import load_runs  # noqa: E402

MILESTONES = [50_000, 100_000]
STRATEGIES = ("qr", "iqn", "fqf", "fqf equal")
RESOLUTIONS = (7, 51)


def agent(strategy: str, n: int) -> str:
    """'sac_qr N=51', 'sac_fqf equal N=7'."""
    return f"sac_{strategy} N={n}"


def comparisons() -> list:
    """The page's decided comparisons, (question, X, Y) for 'X above Y', in the page's order."""
    out = [(f"1. N = 51 against N = 7, {s}", agent(s, 51), agent(s, 7)) for s in ("qr", "iqn", "fqf")]
    out += [("2. strategies at N = 51", agent(x, 51), agent(y, 51)) for x, y in (("qr", "iqn"), ("qr", "fqf"), ("iqn", "fqf"))]
    out += [("3. equal weights at N = 51", agent("fqf", 51), agent("fqf equal", 51)),
            ("3. equal weights at N = 51", agent("fqf equal", 51), agent("fqf equal", 7))]
    return out


COMPARISONS = comparisons()


def agent_of(run) -> str | None:
    """The run's agent, from its config (None for sac.py and anything not SAC's three scripts)."""
    if run.algo not in ("sac_qr", "sac_iqn", "sac_fqf"):
        return None
    config = json.loads((run.path / "config.json").read_text())
    strategy = run.algo.removeprefix("sac_")
    if strategy == "fqf" and config.get("target_atom_weights", "equal") == "equal":
        strategy = "fqf equal"
    return agent(strategy, run.n_quantiles)


def load_agents(dirs: list, last: int) -> dict:
    """{agent: [RunResult by seed]} of every folder's runs with an evaluation, each cut at step last."""
    agents = {}
    for folder in dirs:
        for run in load_runs(folder):
            name = agent_of(run)
            if name is None or not len(run.steps):
                continue
            kept = run.steps <= last
            run.steps, run.returns = run.steps[kept], run.returns[kept]
            agents.setdefault(name, []).append(run)
    for runs in agents.values():
        runs.sort(key=lambda r: r.seed)
    return agents


def draw(agents: dict, out: Path, milestones: list):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    last = max(int(r.steps.max()) for runs in agents.values() for r in runs)
    fig, axes = plt.subplots(1, len(STRATEGIES), figsize=(4 * len(STRATEGIES), 3.8), sharey=True)
    for ax, strategy in zip(axes, STRATEGIES):
        for n in RESOLUTIONS:
            runs = agents.get(agent(strategy, n))
            if runs:
                plot_band(ax, runs, f"N = {n}")
        ax.set_title(f"sac_{strategy}")
        milestone_axis(ax, milestones, last)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="upper left")
    axes[0].set_ylabel("evaluation return")
    fig.suptitle("N = 7 against N = 51 per strategy, SAC, HopperBulletEnv-v0 (mean over seeds, band: lowest to highest)")
    fig.tight_layout()
    fig.savefig(out / "resolution.png", dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dirs", nargs="+", type=Path, help="the new runs' sweep folders (archived with --archive)")
    p.add_argument("--n7", nargs="*", type=Path, default=[], help="the N = 7 side's folders, read only")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--milestones", type=int, nargs="+", default=MILESTONES)
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (default: 2000, as --plot)")
    p.add_argument("--archive", type=Path, help="keep every new run that has reached the last milestone here")
    args = p.parse_args(argv)
    for folder in args.dirs + args.n7:
        if not folder.is_dir():
            print(f"error: no sweep folder {str(folder)!r}", file=sys.stderr)
            return 2
    last = args.milestones[-1]
    agents = load_agents(args.dirs + args.n7, last)
    if not agents:
        print(f"error: no SAC run with an evaluation in {' '.join(map(str, args.dirs + args.n7))}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    names = [n for n in (agent(s, k) for s in STRATEGIES for k in RESOLUTIONS) if n in agents]
    lines = write_tables(agents, names, COMPARISONS, args.milestones, args.out, args.reps)
    draw(agents, args.out, args.milestones)
    if args.archive:
        new = [r for runs in agents.values() for r in runs if r.path.parent in args.dirs and r.steps.max() >= last]
        for r in new:
            archive_run(r.path, read_scalars(r.path), args.archive / r.path.parent.name)
        print(f"archived {len(new)} run(s) at {last} steps into {args.archive}")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
