"""The figures of bench/plots/plot.py (matplotlib, Agg, PNG at 120 dpi): learning curves (the fraction
strategies, the resolutions, TD3 against SAC, the settings of one environment), the calibration W1
over training and return against W1, and rliable's (the IQM with its interval, performance
profiles, the probability of improvement). An expected-value agent (td3, sac: no N) is drawn in
every N's figure of its base algorithm, as the dashed black reference. Each make_* / *_figures
function saves its figures and appends their paths to `written`. docs/plot-outputs.md describes
every figure.
"""

from collections import defaultdict
from pathlib import Path

import numpy as np

from bench.plots.runs import (BASES, EXPECTED_VALUE, STRATEGIES, algo_label, algo_order, calibrated, calibration_score,  # noqa: E402
                       final_score, n_order, n_part, split_algo)
from bench.plots.stats import ALL_ENVS, curve_over_seeds, profile_estimates  # noqa: E402

STRATEGY_COLORS = {"qr": "tab:blue", "iqn": "tab:orange", "fqf": "tab:green"}
BASE_COLORS = {"td3": "tab:red", "sac": "tab:purple"}
BASELINE_COLOR = "black"  # the expected-value agent (td3, sac), dashed in the learning curves
BAND = "mean over seeds ± 1 std"


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display), imported when the first figure is drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def seeds_label(n: int) -> str:
    """'1 seed', '3 seeds': the count of seeds a curve or an interval stands on."""
    return f"{n} seed" if n == 1 else f"{n} seeds"


def label(key) -> str:
    """An (algo, N) entry of a score matrix: 'sac_qr N=7'; 'sac (expected value)' without N."""
    algo, n = key
    return algo_label(algo) if n is None else f"{algo} N={n}"


def save(fig, path: Path, written: list):
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    written.append(path)


# ---------------------------------------------------------------------------------------------
# Learning curves
# ---------------------------------------------------------------------------------------------


def draw(ax, runs: list, label: str, color=None, linestyle="-"):
    """The runs' return curve: mean over seeds, band one std, on the steps every run has."""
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


def make_figures(groups: dict, out: Path, last_evals: int = 5) -> list:
    """Every figure of out/ (not rliable/'s): per environment its fraction strategies, resolutions,
    TD3 against SAC and calibration figures, then the settings figures; returns the files written.
    The expected-value agents (no N) are drawn in each N's fractions and TD3-against-SAC figure."""
    plt = pyplot()
    written = []
    envs = sorted({env for env, _, _ in groups})
    all_ns = sorted({n for _, _, n in groups}, key=n_order)  # None (no N) first
    ns = [n for n in all_ns if n is not None]
    algos = sorted({algo for _, algo, _ in groups}, key=algo_order)
    for env in envs:
        # the three fraction strategies and the expected-value agent, per base algorithm and N
        for base in BASES:
            for n in ns:
                present = [s for s in STRATEGIES if (env, f"{base}_{s}", n) in groups]
                if not present:
                    continue
                fig, ax = plt.subplots(figsize=(6, 4))
                if (env, base, None) in groups:
                    draw(ax, groups[env, base, None], algo_label(base), BASELINE_COLOR, "--")
                for s in present:
                    draw(ax, groups[env, f"{base}_{s}", n], STRATEGIES[s], STRATEGY_COLORS[s])
                missing = [f"{base}_{s}" for s in STRATEGIES if s not in present]
                finish_axes(ax, f"{env}, {BASES[base]}, N = {n}: fraction strategies\n({BAND})", missing)
                save(fig, out / f"{env}__{base}__N{n}__fractions.png", written)
                plt.close(fig)
        # the resolutions, per algorithm (one with no N has none)
        for algo in algos:
            present = [n for n in ns if (env, algo, n) in groups]
            if not present:
                continue
            colors = plt.cm.viridis(np.linspace(0, 0.85, len(present)))
            fig, ax = plt.subplots(figsize=(6, 4))
            for n, color in zip(present, colors):
                draw(ax, groups[env, algo, n], f"N = {n}", color)
            finish_axes(ax, f"{env}, {algo}: resolutions\n({BAND})", [f"N = {n}" for n in ns if n not in present])
            save(fig, out / f"{env}__{algo}__resolutions.png", written)
            plt.close(fig)
        # TD3 against SAC, one panel per fraction strategy, and one of the expected-value agents (in
        # each N's figure; alone, <env>__td3_vs_sac.png, where the environment has no run with N)
        baselines = [b for b in BASES if (env, b, None) in groups]
        env_ns = [n for n in ns if any(e == env for e, _, m in groups if m == n)] or ([None] if baselines else [])
        for n in env_ns:
            panels = [s for s in STRATEGIES if n is not None and any((env, f"{b}_{s}", n) in groups for b in BASES)]
            panels = ([None] if baselines else []) + panels
            if not panels:  # only algorithms outside the grid at this N
                continue
            fig, axes = plt.subplots(1, len(panels), figsize=(max(6, 5 * len(panels)), 4.3), squeeze=False)
            for ax, s in zip(axes[0], panels):
                names = list(BASES) if s is None else [f"{b}_{s}" for b in BASES]
                for base, name in zip(BASES, names):
                    if (env, name, None if s is None else n) in groups:
                        draw(ax, groups[env, name, None if s is None else n], algo_label(name), BASE_COLORS[base],
                             "--" if s is None else "-")
                finish_axes(ax, EXPECTED_VALUE if s is None else STRATEGIES[s],
                            [a for a in names if (env, a, None if s is None else n) not in groups])
            where = "" if n is None else f", N = {n}"
            fig.suptitle(f"{env}{where}: TD3 against SAC\n({BAND})", fontsize=11)
            save(fig, out / f"{env}{n_part(n)}__td3_vs_sac.png", written)
            plt.close(fig)
        calibration_figures(groups, env, algos, all_ns, out, written, last_evals)
    settings_figures(groups, out, written)
    return written


def settings_figures(groups: dict, out: Path, written: list):
    """Where one environment, algorithm and N were run in two or more settings (the default task, a
    noisy one, a forced --tau-sampling, ...; from one or several sweep folders): the settings' return
    curves on one axes, beside their calibration W1 when every run has it:
    <env>__<algo>__N<n>__settings.png."""
    plt = pyplot()
    by_setting = defaultdict(dict)  # (env, algo, n) -> {setting: runs}
    for (_, algo, n), runs in groups.items():
        by_setting[runs[0].env, algo, n][runs[0].setting] = runs
    for (env, algo, n), settings in sorted(by_setting.items(), key=lambda kv: (kv[0][0], algo_order(kv[0][1]), n_order(kv[0][2]))):
        if len(settings) < 2:
            continue
        names = sorted(settings)
        with_w1 = all(calibrated(runs) for runs in settings.values())
        fig, axes = plt.subplots(1, 2 if with_w1 else 1, figsize=(11 if with_w1 else 6, 4.3), squeeze=False)
        for i, name in enumerate(names):
            draw(axes[0, 0], settings[name], name or "default", f"C{i % 10}")
        where = "" if n is None else f", N = {n}"
        finish_axes(axes[0, 0], f"{env}, {algo}{where}: settings\n(mean over seeds ± 1 std)")
        if with_w1:
            ax = axes[0, 1]
            for i, name in enumerate(names):
                draw_calibration(ax, settings[name], name or "default", f"C{i % 10}")
            finish_calibration_axes(ax, "calibration W1 of the critic's Z(s0, a0) to its rollouts", 8)
        save(fig, out / f"{env}__{algo}{n_part(n)}__settings.png", written)
        plt.close(fig)


# ---------------------------------------------------------------------------------------------
# Calibration
# ---------------------------------------------------------------------------------------------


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


def calibration_figures(groups: dict, env: str, algos: list, ns: list, out: Path, written: list, last_evals: int):
    """With calibration.csv in the runs: the calibration W1 over training per algorithm and N (mean
    over seeds, band one std), and each run's return against its calibration W1 (the means of its
    last `last_evals` evaluations)."""
    keys = [(algo, n) for algo in algos for n in ns if (env, algo, n) in groups and calibrated(groups[env, algo, n])]
    if not keys:
        return
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.3))
    for i, (algo, n) in enumerate(keys):
        draw_calibration(ax, groups[env, algo, n], algo_label(algo, n), f"C{i % 10}")
    finish_calibration_axes(ax, f"{env}: calibration W1 of the critic's Z(s0, a0) to its rollouts\n(mean over seeds, band: one std)", 7)
    save(fig, out / f"{env}__calibration_w1.png", written)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4.3))
    for i, (algo, n) in enumerate(keys):
        runs = groups[env, algo, n]
        ax.scatter([calibration_score(r, last_evals) for r in runs], [final_score(r, last_evals) for r in runs],
                   color=f"C{i % 10}", label=algo_label(algo, n), s=18)
    ax.set_title(f"{env}: return against calibration W1\n(one dot per run, each the mean of its last "
                 f"{last_evals} evaluations)", fontsize=10)
    ax.set_xlabel("calibration W1")
    ax.set_ylabel("evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save(fig, out / f"{env}__return_vs_calibration.png", written)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# rliable
# ---------------------------------------------------------------------------------------------


def rliable_figures(env: str, scores: dict, iqm: dict, pairs: list, improvements: dict, out: Path,
                    reps: int, last_evals: int) -> list:
    """One environment's (or ALL_ENVS') rliable figures in out: <env>__iqm.png, a performance profile
    per N, a probability-of-improvement figure per base algorithm and N; returns the files written."""
    from rliable import plot_utils

    plt = pyplot()
    written = []
    unit = "normalised score" if env == ALL_ENVS else "score (return)"
    keys = list(scores)
    fig, ax = plt.subplots(figsize=(6, 0.45 * len(keys) + 1.4))
    for i, key in enumerate(keys):
        point, low, high = iqm[key]
        base, strategy = split_algo(key[0])
        color = BASELINE_COLOR if base and strategy is None else STRATEGY_COLORS.get(strategy, "gray")
        ax.plot([low, high], [i, i], color=color, linewidth=6, alpha=0.6)
        ax.plot([point], [i], "k|", markersize=14)
    ax.set_yticks(range(len(keys)), [f"{label(k)} ({seeds_label(scores[k].shape[0])})" for k in keys], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(f"IQM of the {unit}")
    ax.grid(alpha=0.3, axis="x")
    ax.set_title(f"{env}: interquartile mean, stratified bootstrap 95% CI\n"
                 f"(score: mean of the last {last_evals} evaluations)", fontsize=9)
    save(fig, out / f"{env}__iqm.png", written)
    plt.close(fig)

    # performance profiles, one figure per N (the algorithms at one resolution, and the expected-value
    # agents in each; alone, <env>__performance_profile.png, where no entry has N)
    everything = np.concatenate([v.ravel() for v in scores.values()])
    taus = np.linspace(everything.min() - 1e-9, everything.max(), 81)
    for n in sorted({n for _, n in keys if n is not None}) or [None]:
        at_n = {label(k): scores[k] for k in keys if k[1] == n or k[1] is None}
        profiles, bands = profile_estimates(at_n, taus, reps)
        fig, ax = plt.subplots(figsize=(6, 4))
        plot_utils.plot_performance_profiles(profiles, taus, performance_profile_cis=bands, ax=ax,
                                             xlabel=f"{unit} $\\tau$",
                                             ylabel="fraction of runs with score > $\\tau$")
        # rliable draws no legend; its lines come in the order of at_n (the bands are not lines)
        ax.legend(ax.get_lines()[:len(at_n)], [f"{k} ({seeds_label(at_n[k].shape[0])})" for k in at_n], fontsize=8)
        where = "" if n is None else f", N = {n}"
        ax.set_title(f"{env}{where}: performance profile (bootstrap 95% band)", fontsize=9)
        save(fig, out / f"{env}{n_part(n)}__performance_profile.png", written)
        plt.close(fig)

    # probability of improvement between the fraction strategies, and of each over the expected-value agent
    for base in BASES:
        for n in sorted({n for b, n, _, _ in pairs if b == base}):
            names = [name for b, m, name, _ in pairs if b == base and m == n]
            fig, ax = plt.subplots(figsize=(6, 0.6 * len(names) + 2.0))
            plot_utils.plot_probability_of_improvement(
                {k: improvements[n, k][0] for k in names}, {k: np.array(improvements[n, k][1:]) for k in names}, ax=ax)
            ax.set_xlim(-0.02, 1.02)  # an interval [1, 1] would sit on the frame
            note = f"\n(Y = {base}: the {EXPECTED_VALUE} agent)" if any(k.endswith(f",{base}") for k in names) else ""
            fig.suptitle(f"{env}, {BASES[base]}, N = {n}: P(X > Y), bootstrap 95% CI{note}", fontsize=10)
            save(fig, out / f"{env}__{base}__N{n}__probability_of_improvement.png", written)
            plt.close(fig)
    return written
