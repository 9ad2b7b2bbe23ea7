"""The paper's figures and tables from a sweep's finished runs.

    python bench/plots/plot.py DIR [DIR ...] [--out FIGDIR]        (benchmark.sh --plot DIR calls this)

Reads every run folder of DIR (config.json, eval.csv, summary.json; a folder with summary.json is a
finished run; only finished runs are used; of several DIRs, e.g. one sweep per setting, all together)
and writes into FIGDIR (default the first DIR/plots/):

- learning curves, x = environment steps, y = evaluation return (eval.csv's mean over the
  evaluation episodes), the line the mean over seeds and the band one standard deviation over seeds
  (numpy's std, ddof=0), on the steps every seed has:
  - <env>__<td3|sac>__N<n>__fractions.png: the three fraction strategies, fixed (QR), sampled (IQN),
    learned (FQF), for one base algorithm and N (the paper's Ant figure), and the base algorithm's
    expected-value agent (td3.py, sac.py: no N, the same curve in each N's figure), dashed black,
    labelled e.g. "sac (expected value)";
  - <env>__<algo>__resolutions.png: N = 7, 51, 100 for one algorithm (the paper's Hopper figure;
    none for an expected-value agent);
  - <env>__N<n>__td3_vs_sac.png: TD3 against SAC, one panel per fraction strategy and one of the
    expected-value agents (<env>__td3_vs_sac.png, that panel alone, where the environment has no run
    with N);
- summary.csv / summary.md: per (environment, algorithm, N; N "-" for an expected-value agent, in
  every table), over seeds: the final evaluation
  return (the last row of eval.csv), the best one (the highest row), and the wall time of a run
  (summary.json), each as mean and std;
- runs.csv / runs.md: one row per run, the seeds one by one: its first evaluation (the untrained
  actor), the last, the mean of the last --last-evals (its score in rliable/), the best and its
  step, and its wall time;
- compute_time.csv / compute_time.md: seconds per 1000 environment steps (a run's wall time, which
  includes its evaluations, / steps * 1000) by algorithm and N, and the ratio to the QR variant of
  the same base algorithm (the paper's section 5.1: IQN and FQF took up to 5 times as long as QR);
- rliable/ (Agarwal et al. 2021, computed by the rliable library; --bootstrap-reps resamples, seeded):
  the score of a run is the mean of its last --last-evals (5) evaluation returns (fewer if it has
  fewer); per environment and, when there are two or more (not settings of one), across
  environments on normalised scores:
  - iqm.csv / iqm.md: the interquartile mean over seeds per algorithm and N with its stratified
    bootstrap 95% confidence interval; <env>__iqm.png;
  - <env>__N<n>__performance_profile.png: the fraction of runs scoring above tau, per algorithm
    (the expected-value agents in each N's), with bootstrap 95% bands (<env>__performance_profile.png
    where no run has N);
  - probability_of_improvement.csv / .md and <env>__<td3|sac>__N<n>__probability_of_improvement.png:
    P(X > Y) (a random run of X scores above one of Y) for the three fraction strategies pairwise,
    and of each distributional agent over its expected-value sibling (sac_qr over sac, ...), per
    base algorithm and N, with its 95% interval;
  - across environments (files named all_envs__*): each score min-max normalised per environment,
    0 the mean first evaluation of all the environment's runs (the untrained actor), 1 the best
    evaluation of any run in it (the settings of one environment share its scale: all their runs
    set 0 and 1); an algorithm and N enter with the seeds it has in every environment;
- with calibration.csv in the runs (the scripts' --calibration-episodes): <env>__calibration_w1.png,
  the critic's calibration W1 over training per algorithm and N (mean over seeds, band one std, on
  the steps every seed has), and <env>__return_vs_calibration.png, each run's return against its
  W1 (each the mean of its last --last-evals evaluations): whether approximation quality goes with
  performance; calibration.csv / calibration.md, the two per algorithm and N over seeds and, per
  environment, Spearman's rank correlation of the two over its runs;
- <env>__<algo>__N<n>__settings.png, where one environment, algorithm and N ran in two or more
  settings (below): their return curves on one axes, beside their calibration W1;
- missing.txt, when the sweep is incomplete: the runs asked for (DIR/sweep.json, else every
  combination of the environments, algorithms, N and seeds found) that have not finished.
Runs whose config.json differs in their task (--reward-noise, --action-noise, --sticky-actions,
--obs-noise), in IQN's forced fractions (--tau-sampling, --tau-sampling-target not uniform) or in
what they optimise (--risk not neutral) are never drawn or aggregated with the others: each such
setting counts as an environment of its own, named <env>__<setting> (the setting as in the run
folders' names, utils.naming.setting_label: e.g. Pendulum-v1__rnoise1,
Pendulum-v1__tau-beta0.3,0.3, tasks.risky:RiskyChoice-v0__cvar0.25) in every figure and table.
Figures and tables cover what exists, and say what is missing. Every file, column and figure:
docs/plot-outputs.md.

This file is the entry point (the flags, which runs enter, the order of the outputs); the work is in bench/plots/
    runs.py          reading the run folders, the algorithm grid, a run's scores, what is missing
    stats.py         statistics over seeds and rliable's (IQM, intervals, P(X > Y), profiles)
    tables.py        the tables' rows and their CSV and Markdown writers
    figures.py       the matplotlib figures
"""

import argparse
import os
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, str(ROOT))

from bench.errors import UserError, exit_with  # noqa: E402
from bench.plots.figures import make_figures, rliable_figures  # noqa: E402
from bench.plots.runs import algo_order, load_runs, missing_report, n_order  # noqa: E402
from bench.plots.stats import baseline_pairs, improvements_per_n, iqm_estimates, score_matrices, strategy_pairs  # noqa: E402
from bench.plots.tables import iqm_rows, poi_rows, write_calibration_tables, write_rliable_tables, write_run_tables  # noqa: E402


def rliable_outputs(groups: dict, out: Path, reps: int, last_evals: int) -> list:
    """The rliable tables and figures in out; returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    written, iqm_table, poi_table = [], [], []
    matrices, normalisers = score_matrices(groups, last_evals)
    for env, scores in matrices.items():
        iqm = iqm_estimates(scores, reps)
        pairs = list(strategy_pairs(scores)) + list(baseline_pairs(scores))
        improvements = improvements_per_n(pairs, reps)
        written += rliable_figures(env, scores, iqm, pairs, improvements, out, reps, last_evals)
        iqm_table += iqm_rows(env, scores, iqm)
        poi_table += poi_rows(env, pairs, improvements)
    return written + write_rliable_tables(out, iqm_table, poi_table, last_evals, reps, normalisers)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="benchmark.sh --plot", description=__doc__.split("\n")[0])
    p.add_argument("sweep_dirs", metavar="DIR", nargs="+",
                   help="the sweep's --output-dir; several: their runs drawn together (e.g. one sweep per setting)")
    p.add_argument("--out", help="folder for the figures and tables (default: the first DIR/plots)")
    p.add_argument("--bootstrap-reps", type=int, default=int(os.environ.get("RLIABLE_REPS", 2000)),
                   help="bootstrap resamples of rliable's confidence intervals (default: $RLIABLE_REPS or 2000; "
                        "rliable's own default, 50000, takes minutes per sweep)")
    p.add_argument("--last-evals", type=int, default=5,
                   help="a run's score for rliable: the mean of its last this many evaluations (default: 5)")
    args = p.parse_args(argv)
    if args.bootstrap_reps < 1 or args.last_evals < 1:
        raise UserError("--bootstrap-reps and --last-evals must be at least 1")
    sweep_dirs = [Path(d) for d in args.sweep_dirs]
    for sweep_dir in sweep_dirs:
        if not sweep_dir.is_dir():
            raise UserError(f"{sweep_dir} is not a folder")
    runs_of = {sweep_dir: load_runs(sweep_dir) for sweep_dir in sweep_dirs}
    finished, seen = [], {}
    for sweep_dir, runs in runs_of.items():
        for run in runs:
            if not run.finished:
                continue
            key = (run.task, run.algo, run.n_quantiles, run.seed)
            if seen.setdefault(key, sweep_dir) != sweep_dir:  # two sweeps of one setting: drawn as two seeds
                raise UserError(f"{run.name} ({run.task}) is in two of the folders: {seen[key]} and {sweep_dir}")
            finished.append(run)
    if not finished:
        raise UserError(f"{' '.join(map(str, sweep_dirs))}: no finished run (a run folder with summary.json)")
    out = Path(args.out) if args.out else sweep_dirs[0] / "plots"
    out.mkdir(parents=True, exist_ok=True)

    groups = defaultdict(list)
    for run in sorted(finished, key=lambda r: (r.task, algo_order(r.algo), n_order(r.n_quantiles), r.seed)):
        groups[run.task, run.algo, run.n_quantiles].append(run)  # a setting (--risk) is an environment of its own
    groups = dict(groups)

    figures = make_figures(groups, out, args.last_evals)
    write_run_tables(groups, out, args.last_evals)
    aggregates = rliable_outputs(groups, out / "rliable", args.bootstrap_reps, args.last_evals)
    write_calibration_tables(groups, out, args.last_evals)

    missing = [line if len(sweep_dirs) == 1 else f"{sweep_dir}: {line}"
               for sweep_dir, runs in runs_of.items() for line in missing_report(sweep_dir, runs)]
    (out / "missing.txt").unlink(missing_ok=True)
    print(f"{len(finished)} finished runs in {len(groups)} groups (env, algorithm, N): "
          f"{len(figures)} figures, summary.md/.csv, runs.md/.csv, compute_time.md/.csv in {out}; rliable's IQM, "
          f"performance profiles and probability of improvement ({len(aggregates)} files, scores: mean of "
          f"the last {args.last_evals} evaluations; across environments min-max normalised) in {out / 'rliable'}")
    if missing:
        (out / "missing.txt").write_text("\n".join(missing) + "\n")
        print(f"incomplete sweep: {len(missing)} run(s) asked for have not finished (all in {out / 'missing.txt'}):")
        for line in missing[:10]:
            print(f"  {line}")
        if len(missing) > 10:
            print(f"  ... and {len(missing) - 10} more")
    return 0


if __name__ == "__main__":
    exit_with(main)
