"""The paper's figures and tables from a sweep's finished runs.

    python bench/plot.py DIR [DIR ...] [--out FIGDIR]        (benchmark.sh --plot DIR calls this)

Reads every run folder of DIR (config.json, eval.csv, summary.json; a folder with summary.json is a
finished run; only finished runs are used; of several DIRs, e.g. one sweep per setting, all together)
and writes into FIGDIR (default the first DIR/plots/):

- learning curves, x = environment steps, y = evaluation return (eval.csv's mean over the
  evaluation episodes), the line the mean over seeds and the band one standard deviation over seeds
  (numpy's std, ddof=0), on the steps every seed has:
  - <env>__<td3|sac>__N<n>__fractions.png: the three fraction strategies, fixed (QR), sampled (IQN),
    learned (FQF), for one base algorithm and N (the paper's Ant figure);
  - <env>__<algo>__resolutions.png: N = 7, 51, 100 for one algorithm (the paper's Hopper figure);
  - <env>__N<n>__td3_vs_sac.png: TD3 against SAC, one panel per fraction strategy;
- summary.csv / summary.md: per (environment, algorithm, N), over seeds: the final evaluation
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
  - <env>__N<n>__performance_profile.png: the fraction of runs scoring above tau, per algorithm,
    with bootstrap 95% bands;
  - probability_of_improvement.csv / .md and <env>__<td3|sac>__N<n>__probability_of_improvement.png:
    P(X > Y) (a random run of X scores above one of Y) for the three fraction strategies pairwise,
    per base algorithm and N, with its 95% interval;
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
what they optimise (--risk not neutral) are never drawn or aggregated with the others: each such setting counts as an environment of its own, named <env>__<setting> (e.g.
Pendulum-v1__rnoise1, RiskyChoice-v0__risk-cvar0.25) in every figure and table.
Figures and tables cover what exists, and say what is missing.
"""

import argparse
import csv
import json
import os
import re
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

BASES = {"td3": "TD3", "sac": "SAC"}
STRATEGIES = {"qr": "fixed (QR)", "iqn": "sampled (IQN)", "fqf": "learned (FQF)"}
STRATEGY_COLORS = {"qr": "tab:blue", "iqn": "tab:orange", "fqf": "tab:green"}
BASE_COLORS = {"td3": "tab:red", "sac": "tab:purple"}
RUN_NAME = re.compile(r"^(?P<env>.+)__(?P<algo>[^_].*?)__N(?P<n>\d+)__s(?P<seed>\d+)$")


class UserError(Exception):
    """A mistake in the input: one line on stderr, exit status 2."""


@dataclass
class RunResult:
    """One run folder: its key, its evaluation curve, and, when finished, its summary."""

    env: str
    algo: str
    n_quantiles: int
    seed: int
    path: Path
    steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    returns: np.ndarray = field(default_factory=lambda: np.zeros(0))
    summary: dict = None
    setting: str = ""  # setting_label of its config: "" for the default task and objective
    calibration_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    calibration_w1: np.ndarray = field(default_factory=lambda: np.zeros(0))  # calibration.csv's w1
    calibration_bias: np.ndarray = field(default_factory=lambda: np.zeros(0))  # its mean_error

    @property
    def finished(self) -> bool:
        return self.summary is not None

    @property
    def name(self) -> str:
        """The sweep's folder name of the run (bench/sweep.py's Run.name)."""
        env = self.env.replace(":", "_").replace("/", "_")
        return f"{env}__{self.algo}__N{self.n_quantiles}__s{self.seed}"

    @property
    def task(self) -> str:
        """What the figures and tables call its environment: the env, and its setting when not the
        default, so that runs of different settings are never drawn or aggregated together."""
        return f"{self.env}__{self.setting}" if self.setting else self.env


NOISE_NAMES = {"reward_noise": "rnoise", "action_noise": "anoise", "sticky_actions": "sticky", "obs_noise": "onoise"}


def setting_label(config: dict) -> str:
    """The flags of a run's config.json that change its task (the stochastic-task flags) or what it
    optimises (--risk), as a name part: "" when all are at their defaults, else e.g.
    "rnoise1__sticky0.25__risk-cvar0.25"."""
    parts = [f"{short}{config[name]:g}" for name, short in NOISE_NAMES.items() if config.get(name)]
    parts += [f"{short}-{config[name].replace(':', '')}" for name, short in [("tau_sampling", "tau"), ("tau_sampling_target", "tautarget")]
              if config.get(name, "uniform") != "uniform"]
    if config.get("risk", "neutral") != "neutral":
        parts.append(f"risk-{config['risk']}{config.get('risk_param'):g}")
    return "__".join(parts)


def seeds_label(n: int) -> str:
    """'1 seed', '3 seeds': the count of seeds a curve or an interval stands on."""
    return f"{n} seed" if n == 1 else f"{n} seeds"


def read_eval_csv(path: Path, *columns: str):
    """eval.csv (or calibration.csv, columns w1, mean_error) -> (steps, values of each column), in
    step order; the column mean_return when none is named."""
    with open(path, newline="") as f:
        rows = [row for row in csv.DictReader(f) if row.get("step")]
    steps = np.array([int(row["step"]) for row in rows], dtype=int)
    order = np.argsort(steps, kind="stable")
    values = [np.array([float(row[column]) for row in rows])[order] for column in columns or ("mean_return",)]
    return (steps[order], *values)


def load_runs(sweep_dir: Path) -> list:
    """Every run folder in sweep_dir (finished or not)."""
    runs = []
    for path in sorted(p for p in sweep_dir.iterdir() if p.is_dir()):
        config_path, match = path / "config.json", RUN_NAME.match(path.name)
        if config_path.exists():
            with open(config_path) as f:
                config = json.load(f)
            key = (config["env"], config["algo"], int(config["n_quantiles"]), int(config["seed"]))
            setting = setting_label(config)
        elif match:
            key, setting = (match["env"], match["algo"], int(match["n"]), int(match["seed"])), ""
        else:
            continue  # not a run folder (plots/, slurm/, ...)
        run = RunResult(*key, path=path, setting=setting)
        if (path / "eval.csv").exists():
            run.steps, run.returns = read_eval_csv(path / "eval.csv")
        if (path / "calibration.csv").exists():
            run.calibration_steps, run.calibration_w1, run.calibration_bias = read_eval_csv(
                path / "calibration.csv", "w1", "mean_error")
        if (path / "summary.json").exists() and len(run.steps):
            with open(path / "summary.json") as f:
                run.summary = json.load(f)
        runs.append(run)
    return runs


def split_algo(algo: str):
    """'sac_fqf' -> ('sac', 'fqf'); (None, None) for a name outside the 2 x 3 grid."""
    base, _, strategy = algo.partition("_")
    return (base, strategy) if base in BASES and strategy in STRATEGIES else (None, None)


def algo_order(algo: str):
    base, strategy = split_algo(algo)
    if base is None:
        return (2, 0, algo)
    return (list(BASES).index(base), list(STRATEGIES).index(strategy), algo)


# ---------------------------------------------------------------------------------------------
# Statistics over seeds
# ---------------------------------------------------------------------------------------------


def curve_over_seeds(runs: list):
    """Steps every run has, and the mean and std (ddof=0) over runs of the return at those steps."""
    common = set(runs[0].steps.tolist())
    for run in runs[1:]:
        common &= set(run.steps.tolist())
    steps = np.array(sorted(common), dtype=int)
    table = np.stack([run.returns[np.searchsorted(run.steps, steps)] for run in runs])
    return steps, table.mean(axis=0), table.std(axis=0)


def mean_std(values) -> tuple:
    values = np.asarray(values, dtype=float)
    return float(values.mean()), float(values.std())


def summary_rows(groups: dict) -> list:
    """One row per (env, algo, N): final and best evaluation return and wall time, over seeds."""
    rows = []
    for (env, algo, n), runs in groups.items():
        final = [run.returns[-1] for run in runs]
        best = [run.returns.max() for run in runs]
        wall = [run.summary["wall_time"] for run in runs]
        rows.append({
            "env": env, "algo": algo, "n_quantiles": n, "seeds": len(runs),
            "final_return_mean": mean_std(final)[0], "final_return_std": mean_std(final)[1],
            "best_return_mean": mean_std(best)[0], "best_return_std": mean_std(best)[1],
            "wall_time_mean_s": mean_std(wall)[0], "wall_time_std_s": mean_std(wall)[1],
        })
    return rows


def run_rows(groups: dict, last_evals: int) -> list:
    """One row per run: first, final, score (mean of the last `last_evals`) and best evaluation, the
    best one's step, and the wall time."""
    rows = []
    for (env, algo, n), runs in groups.items():
        for run in runs:
            best = int(np.argmax(run.returns))
            rows.append({"env": env, "algo": algo, "n_quantiles": n, "seed": run.seed,
                         "first_return": float(run.returns[0]), "final_return": float(run.returns[-1]),
                         "score": final_score(run, last_evals), "best_return": float(run.returns[best]),
                         "best_step": int(run.steps[best]), "wall_time_s": float(run.summary["wall_time"])})
    return rows


def compute_time_rows(groups: dict) -> list:
    """Seconds per 1000 steps per (env, algo, N), and the ratio to the same base algorithm's QR."""
    per_1000 = {key: [run.summary["wall_time"] / run.summary["steps"] * 1000 for run in runs]
                for key, runs in groups.items()}
    rows = []
    for (env, algo, n), values in per_1000.items():
        base, _ = split_algo(algo)
        qr = per_1000.get((env, f"{base}_qr", n)) if base else None
        mean, std = mean_std(values)
        rows.append({"env": env, "algo": algo, "n_quantiles": n, "runs": len(values),
                     "s_per_1000_steps_mean": mean, "s_per_1000_steps_std": std,
                     "ratio_to_qr": mean / np.mean(qr) if qr else float("nan")})
    return rows


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------


def write_csv(path: Path, rows: list):
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: f"{v:.6g}" if isinstance(v, float) else v for k, v in row.items()})


def pm(mean, std, digits=1) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def per_env_markdown(title: str, intro: str, rows: list, columns: list, cells) -> str:
    """# title, the intro, then one table per environment (sorted) of its rows: the header `columns`
    (the first left-aligned, the rest right), one line of cells(row) per row, in the rows' order."""
    lines = [f"# {title}", "", intro, ""]
    for env in sorted({row["env"] for row in rows}):
        lines += [f"## {env}", "", "| " + " | ".join(columns) + " |", "|---|" + "---:|" * (len(columns) - 1)]
        lines += ["| " + " | ".join(cells(row)) + " |" for row in rows if row["env"] == env]
        lines.append("")
    return "\n".join(lines)


def summary_markdown(rows: list) -> str:
    return per_env_markdown(
        "Evaluation return per environment, algorithm and N",
        "Mean ± std over seeds. Final: the last evaluation; best: the highest evaluation of each run; "
        "wall time: of one run.", rows,
        ["algorithm", "N", "seeds", "final return", "best return", "wall time per run (s)"],
        lambda r: [r["algo"], str(r["n_quantiles"]), str(r["seeds"]), pm(r["final_return_mean"], r["final_return_std"]),
                   pm(r["best_return_mean"], r["best_return_std"]), pm(r["wall_time_mean_s"], r["wall_time_std_s"])])


def runs_markdown(rows: list, last_evals: int) -> str:
    return per_env_markdown(
        "Every run",
        f"First: the first evaluation (the untrained actor); score: the mean of the last {last_evals} "
        "evaluations (the score of rliable/); best: the highest evaluation, at its step.", rows,
        ["algorithm", "N", "seed", "first", "final", "score", "best (step)", "wall time (s)"],
        lambda r: [r["algo"], str(r["n_quantiles"]), str(r["seed"]), f"{r['first_return']:.1f}",
                   f"{r['final_return']:.1f}", f"{r['score']:.1f}", f"{r['best_return']:.1f} ({r['best_step']})",
                   f"{r['wall_time_s']:.0f}"])


def compute_time_markdown(rows: list) -> str:
    lines = ["# Compute time: seconds per 1000 environment steps", "",
             "A run's wall time (training and its evaluations) / steps * 1000, mean ± std over runs; "
             "in brackets the ratio to the QR variant of the same base algorithm at the same N "
             "(the paper's section 5.1).", ""]
    for env in sorted({row["env"] for row in rows}):
        env_rows = [r for r in rows if r["env"] == env]
        ns = sorted({r["n_quantiles"] for r in env_rows})
        cells = {(r["algo"], r["n_quantiles"]): r for r in env_rows}
        lines += [f"## {env}", "", "| algorithm | " + " | ".join(f"N = {n}" for n in ns) + " |",
                  "|---|" + "---:|" * len(ns)]
        for algo in sorted({r["algo"] for r in env_rows}, key=algo_order):
            row = []
            for n in ns:
                cell = cells.get((algo, n))
                if cell is None:
                    row.append("–")
                    continue
                ratio = "" if np.isnan(cell["ratio_to_qr"]) else f" ({cell['ratio_to_qr']:.2f}x)"
                row.append(pm(cell["s_per_1000_steps_mean"], cell["s_per_1000_steps_std"], 2) + ratio)
            lines.append(f"| {algo} | " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------


def draw(ax, runs: list, label: str, color=None, linestyle="-"):
    steps, mean, std = curve_over_seeds(runs)
    line, = ax.plot(steps, mean, label=f"{label} ({seeds_label(len(runs))})", color=color, linestyle=linestyle)
    ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2, linewidth=0)


def finish_axes(ax, title, missing=()):
    """Title, labels, legend; `missing` names the curves that have no finished run (yet)."""
    if missing:
        ax.text(0.01, 0.01, "no finished runs: " + ", ".join(missing), transform=ax.transAxes,
                fontsize=7, color="gray", va="bottom")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def save(fig, path: Path, written: list):
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    written.append(path)


def make_figures(groups: dict, out: Path, last_evals: int = 5) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    envs = sorted({env for env, _, _ in groups})
    ns = sorted({n for _, _, n in groups})
    algos = sorted({algo for _, algo, _ in groups}, key=algo_order)
    band = "mean over seeds ± 1 std"
    for env in envs:
        # the three fraction strategies, per base algorithm and N
        for base in BASES:
            for n in ns:
                present = [s for s in STRATEGIES if (env, f"{base}_{s}", n) in groups]
                if not present:
                    continue
                fig, ax = plt.subplots(figsize=(6, 4))
                for s in present:
                    draw(ax, groups[env, f"{base}_{s}", n], STRATEGIES[s], STRATEGY_COLORS[s])
                missing = [f"{base}_{s}" for s in STRATEGIES if s not in present]
                finish_axes(ax, f"{env}, {BASES[base]}, N = {n}: fraction strategies\n({band})", missing)
                save(fig, out / f"{env}__{base}__N{n}__fractions.png", written)
                plt.close(fig)
        # the resolutions, per algorithm
        for algo in algos:
            present = [n for n in ns if (env, algo, n) in groups]
            if not present:
                continue
            colors = plt.cm.viridis(np.linspace(0, 0.85, len(present)))
            fig, ax = plt.subplots(figsize=(6, 4))
            for n, color in zip(present, colors):
                draw(ax, groups[env, algo, n], f"N = {n}", color)
            finish_axes(ax, f"{env}, {algo}: resolutions\n({band})", [f"N = {n}" for n in ns if n not in present])
            save(fig, out / f"{env}__{algo}__resolutions.png", written)
            plt.close(fig)
        # TD3 against SAC, one panel per fraction strategy
        for n in ns:
            panels = [s for s in STRATEGIES if any((env, f"{b}_{s}", n) in groups for b in BASES)]
            if not panels:
                continue
            fig, axes = plt.subplots(1, len(panels), figsize=(max(6, 5 * len(panels)), 4.3), squeeze=False)
            for ax, s in zip(axes[0], panels):
                for base in BASES:
                    if (env, f"{base}_{s}", n) in groups:
                        draw(ax, groups[env, f"{base}_{s}", n], f"{base}_{s}", BASE_COLORS[base])
                finish_axes(ax, STRATEGIES[s], [f"{b}_{s}" for b in BASES if (env, f"{b}_{s}", n) not in groups])
            fig.suptitle(f"{env}, N = {n}: TD3 against SAC\n({band})", fontsize=11)
            save(fig, out / f"{env}__N{n}__td3_vs_sac.png", written)
            plt.close(fig)
        calibration_figures(groups, env, algos, ns, out, written, plt, last_evals)
    settings_figures(groups, out, written, plt)
    return written


def settings_figures(groups: dict, out: Path, written: list, plt):
    """Where one environment, algorithm and N were run in two or more settings (the default task, a
    noisy one, a forced --tau-sampling, ...; from one or several sweep folders): the settings' return
    curves on one axes, beside their calibration W1 when every run has it:
    <env>__<algo>__N<n>__settings.png."""
    by_setting = defaultdict(dict)  # (env, algo, n) -> {setting: runs}
    for (_, algo, n), runs in groups.items():
        by_setting[runs[0].env, algo, n][runs[0].setting] = runs
    for (env, algo, n), settings in sorted(by_setting.items(), key=lambda kv: (kv[0][0], algo_order(kv[0][1]), kv[0][2])):
        if len(settings) < 2:
            continue
        names = sorted(settings)
        with_w1 = all(calibrated(runs) for runs in settings.values())
        fig, axes = plt.subplots(1, 2 if with_w1 else 1, figsize=(11 if with_w1 else 6, 4.3), squeeze=False)
        for i, name in enumerate(names):
            draw(axes[0, 0], settings[name], name or "default", f"C{i % 10}")
        finish_axes(axes[0, 0], f"{env}, {algo}, N = {n}: settings\n(mean over seeds ± 1 std)")
        if with_w1:
            ax = axes[0, 1]
            for i, name in enumerate(names):
                draw_calibration(ax, settings[name], name or "default", f"C{i % 10}")
            finish_calibration_axes(ax, "calibration W1 of the critic's Z(s0, a0) to its rollouts", 8)
        save(fig, out / f"{env}__{algo}__N{n}__settings.png", written)
        plt.close(fig)


def draw_calibration(ax, runs: list, label: str, color):
    """The calibration W1 over training of runs: mean over seeds, band one std, on the steps all have."""
    common = sorted(set.intersection(*(set(r.calibration_steps.tolist()) for r in runs)))
    values = np.array([[dict(zip(r.calibration_steps.tolist(), r.calibration_w1))[s] for s in common] for r in runs])
    ax.plot(common, values.mean(0), label=f"{label} ({seeds_label(len(runs))})", color=color)
    ax.fill_between(common, values.mean(0) - values.std(0), values.mean(0) + values.std(0), color=color,
                    alpha=0.15, linewidth=0)


def finish_calibration_axes(ax, title: str, legend_size: int):
    # a log axis: W1 falls by orders of magnitude as the critic catches up with the returns
    positive = all(np.min(line.get_ydata()) > 0 for line in ax.get_lines())
    ax.set_yscale("log" if positive else "linear")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("W1 (return units" + (", log scale)" if positive else ")"))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size)


def calibration_figures(groups: dict, env: str, algos: list, ns: list, out: Path, written: list, plt, last_evals: int):
    """With calibration.csv in the runs: the calibration W1 over training per algorithm and N (mean
    over seeds, band one std), and each run's return against its calibration W1 (the means of its
    last `last_evals` evaluations)."""
    keys = [(algo, n) for algo in algos for n in ns if (env, algo, n) in groups and calibrated(groups[env, algo, n])]
    if not keys:
        return
    fig, ax = plt.subplots(figsize=(7, 4.3))
    for i, (algo, n) in enumerate(keys):
        draw_calibration(ax, groups[env, algo, n], f"{algo} N = {n}", f"C{i % 10}")
    finish_calibration_axes(ax, f"{env}: calibration W1 of the critic's Z(s0, a0) to its rollouts\n(mean over seeds, band: one std)", 7)
    save(fig, out / f"{env}__calibration_w1.png", written)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4.3))
    for i, (algo, n) in enumerate(keys):
        runs = groups[env, algo, n]
        ax.scatter([calibration_score(r, last_evals) for r in runs], [final_score(r, last_evals) for r in runs],
                   color=f"C{i % 10}", label=f"{algo} N = {n}", s=18)
    ax.set_title(f"{env}: return against calibration W1\n(one dot per run, each the mean of its last "
                 f"{last_evals} evaluations)", fontsize=10)
    ax.set_xlabel("calibration W1")
    ax.set_ylabel("evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save(fig, out / f"{env}__return_vs_calibration.png", written)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# rliable aggregates (Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice")
# ---------------------------------------------------------------------------------------------

ALL_ENVS = "all_envs"  # the file prefix and table label of the aggregate across environments


def final_score(run: RunResult, last_evals: int) -> float:
    """A run's score: the mean of its last `last_evals` evaluations (the last one alone is noisier)."""
    return float(np.mean(run.returns[-last_evals:]))


def calibration_score(run: RunResult, last_evals: int) -> float:
    """A run's calibration: the mean W1 of its last `last_evals` calibrations (each from another s0)."""
    return float(np.mean(run.calibration_w1[-last_evals:]))


def spearman(x, y) -> float:
    """Spearman's rank correlation of two equally long samples (ranks 0..n-1; ties broken by order)."""
    rx, ry = (np.argsort(np.argsort(np.asarray(v, dtype=float), kind="stable")) for v in (x, y))
    return float(np.corrcoef(rx, ry)[0, 1])


def calibrated(runs: list) -> bool:
    return all(len(r.calibration_w1) for r in runs)


def calibration_rows(groups: dict, last_evals: int) -> tuple:
    """Per (env, algo, N) whose runs all have calibration.csv: the return score and the calibration
    score over seeds; per env, Spearman's correlation of the two over all its calibrated runs."""
    rows, per_env = [], defaultdict(list)
    for (env, algo, n), runs in groups.items():
        if not calibrated(runs):
            continue
        returns = [final_score(r, last_evals) for r in runs]
        w1 = [calibration_score(r, last_evals) for r in runs]
        bias = [float(np.mean(r.calibration_bias[-last_evals:])) for r in runs]
        per_env[env] += list(zip(returns, w1))
        rows.append({"env": env, "algo": algo, "n_quantiles": n, "seeds": len(runs),
                     "return_mean": mean_std(returns)[0], "return_std": mean_std(returns)[1],
                     "w1_mean": mean_std(w1)[0], "w1_std": mean_std(w1)[1],
                     "mean_error_mean": mean_std(bias)[0], "mean_error_std": mean_std(bias)[1]})
    correlations = {env: (spearman(*zip(*pairs)), len(pairs)) for env, pairs in per_env.items() if len(pairs) >= 3}
    return rows, correlations


def calibration_markdown(rows: list, correlations: dict, last_evals: int) -> str:
    lines = ["# Calibration: the critic's Z(s0, a0) against its rollouts' returns", "",
             f"Per run: return = the mean of its last {last_evals} evaluation returns, W1 = the mean of its last "
             f"{last_evals} calibration W1s (each at another s0); mean ± std over seeds. rho: Spearman's rank "
             "correlation of the two over every run of the environment (negative: the better calibrated "
             "runs, lower W1, return more). Mean error: predicted Q minus the rollouts' mean return, averaged "
             "the same way; W1 >= |mean error|, and what W1 has beyond it is the shape's share.", ""]
    for env in sorted({row["env"] for row in rows}):
        rho = correlations.get(env)
        lines += [f"## {env}", ""]
        if rho:
            lines += [f"rho = {rho[0]:.2f} over {rho[1]} runs", ""]
        lines += ["| algorithm | N | seeds | return | calibration W1 | mean error |", "|---|---:|---:|---:|---:|---:|"]
        for row in [r for r in rows if r["env"] == env]:
            lines.append(f"| {row['algo']} | {row['n_quantiles']} | {row['seeds']} | "
                         f"{pm(row['return_mean'], row['return_std'])} | {pm(row['w1_mean'], row['w1_std'])} | "
                         f"{pm(row['mean_error_mean'], row['mean_error_std'])} |")
        lines.append("")
    return "\n".join(lines)


def score_matrices(groups: dict, last_evals: int) -> dict:
    """{env: {(algo, N): scores (seeds, 1)}} per environment, and under ALL_ENVS {(algo, N): normalised
    scores (seeds, envs)} when two or more environments are there (settings of one environment alone
    are not averaged as if they were tasks), with the normaliser per env."""
    per_env = defaultdict(dict)
    for (env, algo, n), runs in groups.items():
        per_env[env][algo, n] = np.array([[final_score(run, last_evals)] for run in runs])
    per_env = dict(per_env)
    envs = sorted(per_env)
    normalisers = {}
    for env in envs:
        # settings of one environment (noise, forced fractions, risk) share its scale: normalised each
        # by its own best, a setting where nothing learns would look as good as the default
        base_env = next(rs[0].env for (e, _, _), rs in groups.items() if e == env)
        runs = [run for rs in groups.values() for run in rs if run.env == base_env]
        low = float(np.mean([run.returns[0] for run in runs]))
        high = float(max(run.returns.max() for run in runs))
        normalisers[env] = (low, high if high > low else low + 1.0)
    result = {env: per_env[env] for env in envs}
    if len({rs[0].env for rs in groups.values()}) >= 2:
        across = {}
        for key in sorted({k for env in envs for k in per_env[env]}, key=lambda k: (algo_order(k[0]), k[1])):
            if not all(key in per_env[env] for env in envs):
                continue
            seeds = set.intersection(*({r.seed for r in groups[env, key[0], key[1]]} for env in envs))
            if not seeds:
                continue
            columns = []
            for env in envs:
                low, high = normalisers[env]
                by_seed = {}  # one run per seed, the columns aligned by seed (two folders may share one)
                for r in groups[env, key[0], key[1]]:
                    by_seed.setdefault(r.seed, r)
                columns.append([(final_score(by_seed[s], last_evals) - low) / (high - low) for s in sorted(seeds)])
            across[key] = np.array(columns).T
        if across:
            result[ALL_ENVS] = across
    return result, normalisers


def label(key) -> str:
    algo, n = key
    return f"{algo} N={n}"


def iqm_estimates(scores: dict, reps: int, seed: int = 0):
    """rliable's IQM and its stratified bootstrap 95% CI per entry of {key: (runs, tasks)}:
    {key: (iqm, low, high)}, each entry resampled from its own seeded stream (bootstrap_each)."""
    from rliable import metrics

    point, interval = bootstrap_each(scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps, seed)
    return {k: (float(point[k][0]), float(interval[k][0, 0]), float(interval[k][1, 0])) for k in scores}


def bootstrap_each(entries: dict, statistic, reps: int, seed: int):
    """rliable's get_interval_estimates, entry by entry, each from NumPy's global generator seeded with
    `seed`: rliable's StratifiedBootstrap draws its resamples from np.random whatever random_state
    says (rliable 1.2.0), so unseeded the intervals changed from one --plot to the next, and from one
    shared stream an entry's interval would depend on the entries before it. The global state is
    restored afterwards."""
    from rliable import library as rly

    point, interval = {}, {}
    state = np.random.get_state()
    try:
        for key, value in entries.items():
            np.random.seed(seed)
            p, i = rly.get_interval_estimates({key: value}, statistic, reps=reps)
            point[key], interval[key] = p[key], i[key]
    finally:
        np.random.set_state(state)
    return point, interval


def improvement_estimates(pairs: dict, reps: int, seed: int = 0):
    """rliable's probability of improvement P(X > Y) with its 95% CI per {name: (scores_x, scores_y)}."""
    from rliable import metrics

    point, interval = bootstrap_each(pairs, metrics.probability_of_improvement, reps, seed)
    return {k: (float(point[k]), *map(float, np.ravel(interval[k]))) for k in pairs}


def profile_estimates(scores: dict, taus: np.ndarray, reps: int, seed: int = 0):
    """rliable's performance profile (fraction of runs above each tau) with bootstrap 95% bands."""
    return bootstrap_each(scores, lambda x: score_distribution(x, taus), reps, seed)


def score_distribution(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """rliable's score_distributions (fraction of all runs' scores above each tau) without its
    np.vectorize over taus, which took most of --plot's time; tests check the two agree."""
    return (scores.reshape(-1, 1) > taus.reshape(1, -1)).mean(axis=0)


def strategy_pairs(scores: dict):
    """(base, N, 'x,y', (scores_x, scores_y)) for the fraction strategies pairwise where both exist."""
    order = list(STRATEGIES)
    for base in BASES:
        for n in sorted({n for _, n in scores}):
            for i, x in enumerate(order):
                for y in order[i + 1:]:
                    kx, ky = (f"{base}_{x}", n), (f"{base}_{y}", n)
                    if kx in scores and ky in scores:
                        yield base, n, f"{base}_{x},{base}_{y}", (scores[kx], scores[ky])


def rliable_outputs(groups: dict, out: Path, reps: int, last_evals: int) -> list:
    """The rliable tables and figures in out; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    out.mkdir(parents=True, exist_ok=True)
    written = []
    matrices, normalisers = score_matrices(groups, last_evals)
    iqm_rows, poi_rows = [], []
    for env, scores in matrices.items():
        normalised = env == ALL_ENVS
        unit = "normalised score" if normalised else "score (return)"
        iqm = iqm_estimates(scores, reps)
        for key, (point, low, high) in iqm.items():
            iqm_rows.append({"env": env, "algo": key[0], "n_quantiles": key[1], "seeds": scores[key].shape[0],
                             "tasks": scores[key].shape[1], "iqm": point, "ci_low": low, "ci_high": high})
        keys = list(scores)
        fig, ax = plt.subplots(figsize=(6, 0.45 * len(keys) + 1.4))
        for i, key in enumerate(keys):
            point, low, high = iqm[key]
            base, strategy = split_algo(key[0])
            ax.plot([low, high], [i, i], color=STRATEGY_COLORS.get(strategy, "gray"), linewidth=6, alpha=0.6)
            ax.plot([point], [i], "k|", markersize=14)
        ax.set_yticks(range(len(keys)), [f"{label(k)} ({seeds_label(scores[k].shape[0])})" for k in keys], fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel(f"IQM of the {unit}")
        ax.grid(alpha=0.3, axis="x")
        ax.set_title(f"{env}: interquartile mean, stratified bootstrap 95% CI\n"
                     f"(score: mean of the last {last_evals} evaluations)", fontsize=9)
        save(fig, out / f"{env}__iqm.png", written)
        plt.close(fig)

        # performance profiles, one figure per N (the algorithms at one resolution)
        everything = np.concatenate([v.ravel() for v in scores.values()])
        taus = np.linspace(everything.min() - 1e-9, everything.max(), 81)
        for n in sorted({n for _, n in keys}):
            at_n = {label(k): scores[k] for k in keys if k[1] == n}
            profiles, bands = profile_estimates(at_n, taus, reps)
            fig, ax = plt.subplots(figsize=(6, 4))
            plot_utils.plot_performance_profiles(profiles, taus, performance_profile_cis=bands, ax=ax,
                                                 xlabel=f"{unit} $\\tau$",
                                                 ylabel="fraction of runs with score > $\\tau$")
            # rliable draws no legend; its lines come in the order of at_n (the bands are not lines)
            ax.legend(ax.get_lines()[:len(at_n)], [f"{k} ({seeds_label(at_n[k].shape[0])})" for k in at_n], fontsize=8)
            ax.set_title(f"{env}, N = {n}: performance profile (bootstrap 95% band)", fontsize=9)
            save(fig, out / f"{env}__N{n}__performance_profile.png", written)
            plt.close(fig)

        # probability of improvement between the fraction strategies
        pairs = list(strategy_pairs(scores))
        estimates = {}  # (N, 'x,y') -> (point, low, high): one pair's name recurs at every N
        for n in sorted({n for _, n, _, _ in pairs}):
            at_n = improvement_estimates({name: xy for _, m, name, xy in pairs if m == n}, reps)
            estimates.update({(n, name): value for name, value in at_n.items()})
        for base, n, name, (x, y) in pairs:
            point, low, high = estimates[n, name]
            poi_rows.append({"env": env, "base": base, "n_quantiles": n, "x": name.split(",")[0],
                             "y": name.split(",")[1], "seeds_x": x.shape[0], "seeds_y": y.shape[0],
                             "p_x_better": point, "ci_low": low, "ci_high": high})
        for base in BASES:
            for n in sorted({n for b, n, _, _ in pairs if b == base}):
                names = [name for b, m, name, _ in pairs if b == base and m == n]
                fig, ax = plt.subplots(figsize=(6, 0.6 * len(names) + 2.0))
                plot_utils.plot_probability_of_improvement(
                    {k: estimates[n, k][0] for k in names}, {k: np.array(estimates[n, k][1:]) for k in names}, ax=ax)
                ax.set_xlim(-0.02, 1.02)  # an interval [1, 1] would sit on the frame
                fig.suptitle(f"{env}, {BASES[base]}, N = {n}: P(X > Y), bootstrap 95% CI", fontsize=10)
                save(fig, out / f"{env}__{base}__N{n}__probability_of_improvement.png", written)
                plt.close(fig)

    write_csv(out / "iqm.csv", iqm_rows)
    (out / "iqm.md").write_text(iqm_markdown(iqm_rows, last_evals, reps, normalisers))
    written += [out / "iqm.csv", out / "iqm.md"]
    if poi_rows:
        write_csv(out / "probability_of_improvement.csv", poi_rows)
        (out / "probability_of_improvement.md").write_text(poi_markdown(poi_rows, last_evals, reps))
        written += [out / "probability_of_improvement.csv", out / "probability_of_improvement.md"]
    return written


def iqm_markdown(rows: list, last_evals: int, reps: int, normalisers: dict) -> str:
    lines = ["# Interquartile mean (rliable) per environment, algorithm and N", "",
             f"Score of a run: the mean of its last {last_evals} evaluation returns. IQM over seeds (the mean "
             f"of the middle 50 % of the scores), in brackets its stratified bootstrap 95% confidence "
             f"interval ({reps} resamples). With few seeds the interval is wide and the IQM close to the "
             f"median.", ""]
    for env in sorted({r["env"] for r in rows}, key=lambda e: (e == ALL_ENVS, e)):
        if env == ALL_ENVS:
            lines += ["## All environments, normalised", "",
                      "Per environment (score - low) / (high - low); low: the mean first evaluation of all its "
                      "runs (the untrained actor), high: the best evaluation of any of its runs: " +
                      "; ".join(f"{e} {lo:.1f} to {hi:.1f}" for e, (lo, hi) in normalisers.items()) + ".", ""]
        else:
            lines += [f"## {env}", ""]
        lines += ["| algorithm | N | seeds | IQM [95% CI] |", "|---|---:|---:|---:|"]
        digits = 3 if env == ALL_ENVS else 1
        for r in [r for r in rows if r["env"] == env]:
            lines.append(f"| {r['algo']} | {r['n_quantiles']} | {r['seeds']} | {r['iqm']:.{digits}f} "
                         f"[{r['ci_low']:.{digits}f}, {r['ci_high']:.{digits}f}] |")
        lines.append("")
    return "\n".join(lines)


def poi_markdown(rows: list, last_evals: int, reps: int) -> str:
    lines = ["# Probability of improvement (rliable) between the fraction strategies", "",
             f"P(X > Y): the probability that a run of X scores above a run of Y (Mann-Whitney U / "
             f"(m n); ties count half), score the mean of the last {last_evals} evaluations; across "
             f"environments the mean of the per-environment probabilities. In brackets the stratified "
             f"bootstrap 95% interval ({reps} resamples). 0.5: no evidence either way.", ""]
    lines += ["| environment | base | N | X | Y | seeds X / Y | P(X > Y) [95% CI] |",
              "|---|---|---:|---|---|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['env']} | {BASES[r['base']]} | {r['n_quantiles']} | {r['x']} | {r['y']} "
                     f"| {r['seeds_x']} / {r['seeds_y']} | {r['p_x_better']:.2f} [{r['ci_low']:.2f}, {r['ci_high']:.2f}] |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# What is missing
# ---------------------------------------------------------------------------------------------


def expected_runs(sweep_dir: Path, runs: list) -> list:
    """The names of the runs asked for: sweep.json's list, else every combination of what exists."""
    sweep_json = sweep_dir / "sweep.json"
    if sweep_json.exists():
        with open(sweep_json) as f:
            names = json.load(f)["runs"]
        return names + [run.name for run in runs if run.name not in names]
    keys = [sorted({getattr(run, k) for run in runs}) for k in ("env", "algo", "n_quantiles", "seed")]
    return [f"{e}__{a}__N{n}__s{s}" for e in keys[0] for a in keys[1] for n in keys[2] for s in keys[3]]


def missing_report(sweep_dir: Path, runs: list) -> list:
    """One line per run asked for that has not finished, saying how far it got."""
    by_name = {run.name: run for run in runs}
    lines = []
    for name in expected_runs(sweep_dir, runs):
        run = by_name.get(name)
        if run is not None and run.finished:
            continue
        if run is None:
            state = "not started"
        elif (run.path / "failed.json").exists():
            with open(run.path / "failed.json") as f:
                state = f"failed (exit {json.load(f)['exit_code']}), log {run.path / 'run.log'}"
        else:
            state = f"unfinished, last evaluation at step {run.steps[-1]}" if len(run.steps) else "unfinished"
        lines.append(f"{name}: {state}")
    return lines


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
    for run in sorted(finished, key=lambda r: (r.task, algo_order(r.algo), r.n_quantiles, r.seed)):
        groups[run.task, run.algo, run.n_quantiles].append(run)  # a setting (--risk) is an environment of its own
    groups = dict(groups)

    figures = make_figures(groups, out, args.last_evals)
    summary, compute = summary_rows(groups), compute_time_rows(groups)
    write_csv(out / "summary.csv", summary)
    write_csv(out / "compute_time.csv", compute)
    (out / "summary.md").write_text(summary_markdown(summary))
    (out / "compute_time.md").write_text(compute_time_markdown(compute))
    per_run = run_rows(groups, args.last_evals)
    write_csv(out / "runs.csv", per_run)
    (out / "runs.md").write_text(runs_markdown(per_run, args.last_evals))
    aggregates = rliable_outputs(groups, out / "rliable", args.bootstrap_reps, args.last_evals)
    calibration, correlations = calibration_rows(groups, args.last_evals)
    if calibration:
        write_csv(out / "calibration.csv", calibration)
        (out / "calibration.md").write_text(calibration_markdown(calibration, correlations, args.last_evals))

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
    try:
        sys.exit(main())
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
