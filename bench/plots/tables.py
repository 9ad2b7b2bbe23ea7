"""The tables of bench/plots/plot.py: what each holds (its rows: per environment, algorithm and N, or per
run) and how it is written, as CSV (every float to 6 significant digits) and as Markdown (one table
per environment): summary, runs, compute_time, calibration, and rliable's iqm and
probability_of_improvement. docs/plot-outputs.md describes every column.
"""

import csv
from collections import defaultdict
from pathlib import Path

import numpy as np

from bench.plots.runs import (BASES, EXPECTED_VALUE, NO_N, algo_order, calibrated, calibration_score, final_score,  # noqa: E402
                       n_cell, n_order, split_algo)
from bench.plots.stats import ALL_ENVS, mean_std, spearman  # noqa: E402


# ---------------------------------------------------------------------------------------------
# Rows
# ---------------------------------------------------------------------------------------------


def summary_rows(groups: dict) -> list:
    """One row per (env, algo, N): final and best evaluation return and wall time, over seeds."""
    rows = []
    for (env, algo, n), runs in groups.items():
        final = [run.returns[-1] for run in runs]
        best = [run.returns.max() for run in runs]
        wall = [run.summary["wall_time"] for run in runs]
        rows.append({
            "env": env, "algo": algo, "n_quantiles": n_cell(n), "seeds": len(runs),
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
            rows.append({"env": env, "algo": algo, "n_quantiles": n_cell(n), "seed": run.seed,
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
        qr = per_1000.get((env, f"{base}_qr", n)) if base and n is not None else None
        mean, std = mean_std(values)
        rows.append({"env": env, "algo": algo, "n_quantiles": n_cell(n), "runs": len(values),
                     "s_per_1000_steps_mean": mean, "s_per_1000_steps_std": std,
                     "ratio_to_qr": mean / np.mean(qr) if qr else float("nan")})
    return rows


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
        rows.append({"env": env, "algo": algo, "n_quantiles": n_cell(n), "seeds": len(runs),
                     "return_mean": mean_std(returns)[0], "return_std": mean_std(returns)[1],
                     "w1_mean": mean_std(w1)[0], "w1_std": mean_std(w1)[1],
                     "mean_error_mean": mean_std(bias)[0], "mean_error_std": mean_std(bias)[1]})
    correlations = {env: (spearman(*zip(*pairs)), len(pairs)) for env, pairs in per_env.items() if len(pairs) >= 3}
    return rows, correlations


def iqm_rows(env: str, scores: dict, iqm: dict) -> list:
    """One row per (algo, N) of one environment's score matrix: its IQM and interval (iqm_estimates)."""
    return [{"env": env, "algo": key[0], "n_quantiles": n_cell(key[1]), "seeds": scores[key].shape[0],
             "tasks": scores[key].shape[1], "iqm": point, "ci_low": low, "ci_high": high}
            for key, (point, low, high) in iqm.items()]


def poi_rows(env: str, pairs: list, estimates: dict) -> list:
    """One row per pair of fraction strategies (strategy_pairs) and per distributional agent against
    its expected-value sibling (baseline_pairs) of one environment: P(X > Y) and its interval
    (improvements_per_n's estimates); N is X's (the expected-value Y has none)."""
    rows = []
    for base, n, name, (x, y) in pairs:
        point, low, high = estimates[n, name]
        rows.append({"env": env, "base": base, "n_quantiles": n, "x": name.split(",")[0],
                     "y": name.split(",")[1], "seeds_x": x.shape[0], "seeds_y": y.shape[0],
                     "p_x_better": point, "ci_low": low, "ci_high": high})
    return rows


# ---------------------------------------------------------------------------------------------
# Writers
# ---------------------------------------------------------------------------------------------


def write_csv(path: Path, rows: list):
    """The rows (dicts with the same keys) as CSV, the keys the header; floats to 6 significant digits."""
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
             f"(the paper's section 5.1). An expected-value agent has no N: its column is N = {NO_N}.", ""]
    for env in sorted({row["env"] for row in rows}):
        env_rows = [r for r in rows if r["env"] == env]
        ns = sorted({r["n_quantiles"] for r in env_rows}, key=lambda n: n_order(None if n == NO_N else n))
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
    lines = ["# Probability of improvement (rliable) between the fraction strategies, and over the expected-value agent",
             "", f"P(X > Y): the probability that a run of X scores above a run of Y (Mann-Whitney U / "
             f"(m n); ties count half), score the mean of the last {last_evals} evaluations; across "
             f"environments the mean of the per-environment probabilities. In brackets the stratified "
             f"bootstrap 95% interval ({reps} resamples). 0.5: no evidence either way. Where Y is td3 or sac, "
             "the expected-value agent of X's base algorithm (it has no N; N is X's), P(X > Y) says whether "
             "the distributional critic helps.", ""]
    lines += ["| environment | base | N | X | Y | seeds X / Y | P(X > Y) [95% CI] |",
              "|---|---|---:|---|---|---:|---:|"]
    for r in rows:
        y = f"{r['y']} ({EXPECTED_VALUE})" if r["y"] in BASES else r["y"]
        lines.append(f"| {r['env']} | {BASES[r['base']]} | {r['n_quantiles']} | {r['x']} | {y} "
                     f"| {r['seeds_x']} / {r['seeds_y']} | {r['p_x_better']:.2f} [{r['ci_low']:.2f}, {r['ci_high']:.2f}] |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# The files
# ---------------------------------------------------------------------------------------------


def write_run_tables(groups: dict, out: Path, last_evals: int) -> list:
    """summary, compute_time and runs (.csv and .md) in out; returns the files written."""
    summary, compute = summary_rows(groups), compute_time_rows(groups)
    write_csv(out / "summary.csv", summary)
    write_csv(out / "compute_time.csv", compute)
    (out / "summary.md").write_text(summary_markdown(summary))
    (out / "compute_time.md").write_text(compute_time_markdown(compute))
    per_run = run_rows(groups, last_evals)
    write_csv(out / "runs.csv", per_run)
    (out / "runs.md").write_text(runs_markdown(per_run, last_evals))
    return [out / name for name in ("summary.csv", "compute_time.csv", "summary.md", "compute_time.md",
                                    "runs.csv", "runs.md")]


def write_rliable_tables(out: Path, iqm: list, poi: list, last_evals: int, reps: int, normalisers: dict) -> list:
    """iqm.csv/.md and, when there are pairs of strategies, probability_of_improvement.csv/.md in
    out; returns the files written."""
    write_csv(out / "iqm.csv", iqm)
    (out / "iqm.md").write_text(iqm_markdown(iqm, last_evals, reps, normalisers))
    written = [out / "iqm.csv", out / "iqm.md"]
    if poi:
        write_csv(out / "probability_of_improvement.csv", poi)
        (out / "probability_of_improvement.md").write_text(poi_markdown(poi, last_evals, reps))
        written += [out / "probability_of_improvement.csv", out / "probability_of_improvement.md"]
    return written


def write_calibration_tables(groups: dict, out: Path, last_evals: int) -> list:
    """calibration.csv/.md in out when some group's runs all have calibration.csv; the files written."""
    calibration, correlations = calibration_rows(groups, last_evals)
    if not calibration:
        return []
    write_csv(out / "calibration.csv", calibration)
    (out / "calibration.md").write_text(calibration_markdown(calibration, correlations, last_evals))
    return [out / "calibration.csv", out / "calibration.md"]
