"""What bench/tuning/tune.py's studies leave to read: per study OUTPUT_DIR/<study>/tune.csv and tune.md (every
trial: parameters, score, state, steps reached, wall time; the best) and optuna's figures as PNGs; across
studies OUTPUT_DIR/tune.md and tune.csv, the paper's rule applied: one shared set, each variant's own
learning rates, against the scripts' defaults of now.

The paper "did not use the best tuning results directly but instead built a single hyperparameter set,
adapting only learning rates" and does not say how the shared values were chosen; here a parameter
that is not a learning rate gets the median of the studies' best values (a categorical one the most
common best): the value nearest to all of them.
"""

import csv
import statistics
import time
from collections import Counter
from pathlib import Path

from bench.tuning.study import SCORE_EVALS, TRIAL_SEED, folder_of, load, quiet_optuna

COLUMNS = ["number", "state", "score", "steps", "wall_s", "folder", "note"]


def is_learning_rate(name: str) -> bool:
    return name.endswith("learning_rate")


def fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.3g}" if value != 0 and (abs(value) < 1e-2 or abs(value) >= 1e4) else f"{value:.4g}"
    return "" if value is None else str(value)


def trial_rows(study, space: dict) -> list:
    """One row per trial; a retried trial's row says which it continues."""
    rows = []
    for t in study.get_trials(deepcopy=False):
        state = t.state.name.lower()
        value = t.value if t.state.name == "COMPLETE" else None
        if t.state.name == "PRUNED" and t.intermediate_values:
            value = t.intermediate_values[max(t.intermediate_values)]  # its score when it was pruned
        note = t.user_attrs.get("note", "")
        if "retry_of" in t.user_attrs:
            note = (f"continues trial {t.user_attrs['retry_of']} ({t.user_attrs.get('why', '')}) " + note).strip()
        row = {"number": t.number, "state": state, "score": value, "steps": t.user_attrs.get("steps"),
               "wall_s": t.user_attrs.get("wall_s"), "folder": folder_of(t), "note": note}
        row.update({name: t.params.get(name) for name in space})
        rows.append(row)
    return rows


def write_csv(path: Path, rows: list, columns: list):
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row.get(k) is None else row[k]) for k in columns})


def figures(study, folder: Path, space: dict) -> list:
    """optuna's figures of one study, as PNGs: the optimisation history, the intermediate values (what
    the pruner saw), the score against each parameter (slice), the parameter importances (two or more
    parameters). Returns the files written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna.visualization.matplotlib as ov
    from optuna.trial import TrialState
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    made = []
    plots = [("history.png", ov.plot_optimization_history), ("intermediate.png", ov.plot_intermediate_values),
             ("slice.png", ov.plot_slice)]  # slice: each complete trial's score against each parameter
    if len(space) >= 2 and len(complete) >= 2:
        plots.append(("importances.png", ov.plot_param_importances))
    for name, plot in plots:
        if not complete and name in ("history.png", "slice.png"):
            continue
        try:
            ax = plot(study)
        except Exception as e:  # too few trials for a figure: say so in tune.md, go on
            print(f"  {study.study_name}: no {name} ({str(e).splitlines()[0]})")
            continue
        ax = ax.flat[0] if hasattr(ax, "flat") else ax
        if name == "intermediate.png" and len(study.trials) > 10 and ax.get_legend():
            ax.get_legend().remove()  # one entry per trial would crowd out the axes
        fig = ax.figure
        fig.set_size_inches(7, 4.5)
        fig.tight_layout()
        fig.savefig(folder / name, dpi=110)
        plt.close(fig)
        made.append(name)
    return made


def write_study(config: dict, spec: dict, study) -> dict:
    """tune.csv, tune.md and the figures of one study; returns its best (None if no trial completed)."""
    folder = Path(config["output_dir"]) / spec["name"]
    folder.mkdir(parents=True, exist_ok=True)
    space = spec["space"]
    rows = trial_rows(study, space)
    write_csv(folder / "tune.csv", rows, COLUMNS[:3] + list(space) + COLUMNS[3:])
    counts = Counter(row["state"] for row in rows)
    complete = [row for row in rows if row["state"] == "complete"]
    best = max(complete, key=lambda row: row["score"]) if complete else None
    made = figures(study, folder, space)
    n = "" if spec["n_quantiles"] is None else f", N = {spec['n_quantiles']}"
    lines = [f"# Study {spec['name']}", "",
             f"{spec['algo']} on {spec['env']}{n}: {config['trials']} trials asked, "
             + ", ".join(f"{counts[s]} {s}" for s in ["complete", "pruned", "failed", "running", "waiting"] if counts[s])
             + f" (written {time.strftime('%Y-%m-%d %H:%M')}).", "",
             f"Each trial: up to {config['total_timesteps']} steps, --seed {TRIAL_SEED}, {config['eval_episodes']} "
             f"evaluation episodes every {config['eval_freq']} steps; score the mean of its last {SCORE_EVALS} "
             f"evaluation returns; optuna's median pruner from step {int(config['total_timesteps'] / 3)} on; "
             f"TPE sampler from --sampler-seed {config['sampler_seed']} (with the worker and the trials so far)."
             + (f" Flags of every trial: `{' '.join(config['extra_args'])}`." if config["extra_args"] else ""), "",
             "Search space: " + "; ".join(f"{k} {v['distribution']} " + (str(v['choices']) if 'choices' in v else
                                                                          f"[{fmt(v['low'])}, {fmt(v['high'])}]")
                                          + f" (the script's default {fmt(spec['defaults'].get(k))})"
                                          for k, v in space.items()) + ".", ""]
    if best:
        lines += ["Best: trial " + str(best["number"]) + f", score {best['score']:.1f}, "
                  + ", ".join(f"{k} {fmt(best[k])}" for k in space) + f" (folder `{best['folder']}`).", ""]
    else:
        lines += ["No trial has completed yet.", ""]
    lines += [f"![{name}]({name})" for name in made] + [""]
    header = ["trial", "state", "score", *space, "steps", "wall (s)", "note"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [row["number"], row["state"], "" if row["score"] is None else f"{row['score']:.1f}",
                 *(fmt(row[k]) for k in space), fmt(row["steps"]),
                 "" if row["wall_s"] is None else f"{row['wall_s']:.0f}", row["note"]]
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    (folder / "tune.md").write_text("\n".join(lines) + "\n")
    return best


def shared_set(bests: dict, specs: list) -> dict:
    """The paper's rule: each parameter that is not a learning rate, one value for all (the median of
    the studies' bests; categorical: the most common); learning rates stay each variant's own."""
    shared = {}
    names = {k for spec in specs for k in spec["space"] if not is_learning_rate(k)}
    for name in sorted(names):
        values = [best[name] for best in bests.values() if best and best.get(name) is not None]
        if not values:
            continue
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            median = statistics.median(values)
            shared[name] = round(median) if all(isinstance(v, int) for v in values) else median
        else:
            shared[name] = Counter(values).most_common(1)[0][0]
    return shared


def write(config: dict) -> int:
    """Every study's report, and the summary across studies. Returns 0."""
    quiet_optuna()
    out = Path(config["output_dir"])
    bests, rows = {}, []
    for spec in config["studies"]:
        try:
            study = load(config, spec)
        except KeyError:  # --report of a study not started
            print(f"  {spec['name']}: no such study in {config['storage']}")
            continue
        bests[spec["name"]] = best = write_study(config, spec, study)
        for name in spec["space"]:
            default = spec["defaults"].get(name)
            value = best[name] if best else None
            ratio = value / default if isinstance(value, (int, float)) and isinstance(default, (int, float)) \
                and default and not isinstance(value, bool) else None
            rows.append({"study": spec["name"], "parameter": name, "best": value, "default": default,
                         "best_over_default": ratio, "score": best["score"] if best else None,
                         "trial": best["number"] if best else None})
    write_csv(out / "tune.csv", rows, ["study", "parameter", "best", "default", "best_over_default", "score", "trial"])
    shared = shared_set(bests, config["studies"])
    lines = ["# Tuning: the paper's rule applied", "",
             "Each study's best set (the complete trial with the highest score), and the one shared set the paper "
             "builds from them: every parameter that is not a learning rate one value for all variants (here the "
             "median of the studies' bests), the learning rates each variant's own. Per study: `<study>/tune.md`.", "",
             "| study | parameter | best | script default | best / default | best score | trial |", "|---|---|---:|---:|---:|---:|---:|"]
    for row in rows:
        ratio = "" if row["best_over_default"] is None else f"{row['best_over_default']:.2f}"
        lines.append(f"| [{row['study']}]({row['study']}/tune.md) | {row['parameter']} | {fmt(row['best'])} | "
                     f"{fmt(row['default'])} | {ratio} | "
                     + ("" if row["score"] is None else f"{row['score']:.1f}") + f" | {fmt(row['trial'])} |")
    lines += ["", "The shared set: " + (", ".join(f"{k} {fmt(v)}" for k, v in shared.items()) if shared else
                                       "the search space holds only learning rates; every other parameter stays at "
                                       "the scripts' defaults") + ".", "",
              "Each variant's flags under the rule:", ""]
    for spec in config["studies"]:
        best = bests.get(spec["name"])
        if not best:
            lines.append(f"- {spec['name']}: no complete trial yet")
            continue
        flags = {**shared, **{k: best[k] for k in spec["space"] if is_learning_rate(k)}}
        words = " ".join(f"--{k.replace('_', '-')} {fmt(v)}" for k, v in flags.items())
        lines.append(f"- {spec['name']}: `{words}`")
    (out / "tune.md").write_text("\n".join(lines) + "\n")
    print(f"tables and figures: {out / 'tune.md'}, and <study>/tune.md for each study")
    return 0

