"""The quantile-gap ladder (issue 30): why IQN and FQF trail QR under SAC, one change per rung.

    python bench/experiments/quantile_gap.py runs/quantile_gap [--out docs/figures/quantile_gap]

DIR holds one sweep folder per rung (DIR/<rung>/<env>__<algo>__N7__s<seed>/, benchmark.sh's run
folders), all SAC on HopperBulletEnv-v0, 50k steps, N = 7, learning rate 3e-4. A rung's runs made
before (the same code, the same flags, made in another folder) join it from a runs.csv of
`benchmark.sh --plot` (REUSED): their scores only, marked as reused; curves and mechanisms are
drawn from the runs of DIR alone. Writes into --out:

- runs.csv: every run of DIR and of the runs.csv files of LADDER_RUNS (the ladder's earlier --out
  folders), its first, final and best evaluation, score and wall time; the runs of LADDER_RUNS join
  their rungs as runs made before;
- ladder.md / ladder.csv: per rung its scores (mean of the last 5 evaluations, the sweep's score),
  rliable's IQM with its stratified bootstrap 95% CI, P(rung > sac_qr), P(rung > sac_iqn),
  P(rung > sac_fqf) and P(rung > sac) with theirs;
  below it, the comparisons the page's rules decided before their runs (DECIDED): P(rung > other)
  as pairs won, and the exact one-sided rank (Mann-Whitney) test's p;
- curves.png: the evaluation return over the steps, per rung (mean over its seeds, each seed thin);
- mechanisms.png: per rung over the steps (mean over seeds): the critic loss, the critic's mean
  predicted quantile, alpha, the policy's entropy, the calibration bias (predicted Q minus the mean
  discounted return from the calibration state) and FQF's fraction spread (total variation from equal).

The policy's entropy is not logged by the scripts; it is read off the logged alpha loss, which is
-log(alpha) (E[log pi] - dim(A)): H = -E[log pi] = alpha_loss / log(alpha) - dim(A), Hopper's dim(A) = 3
(alpha read after its step, the loss before: a 3e-4 step apart).
"""

import argparse
import csv
import itertools
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, str(ROOT))
from bench.plots.runs import final_score, load_runs  # noqa: E402
from bench.plots.stats import improvement_estimates, iqm_estimates  # noqa: E402

LAST_EVALS = 5  # a run's score: the mean of its last 5 evaluations (the sweep's)
REPS = 2000  # bootstrap resamples, as benchmark.sh --plot
ACTION_DIM = 3  # HopperBulletEnv-v0
# The rungs, in the ladder's order: folder, what it is (later rungs: any other folder, after these)
RUNGS = {
    "qr": "sac_qr: fixed fractions, one output per quantile",
    "iqn_fixed": "sac_iqn --fraction-sampling fixed: the implicit critic at QR's fractions",
    "iqn": "sac_iqn: sampled fractions",
    "fqf": "sac_fqf: learned fractions",
    "sac": "sac: the expected-value SAC",
    "fqf_width": "sac_fqf --target-atom-weights width: FQF's target atoms weighted by their steps",
    "iqn_fixed_outside": "sac_iqn --target-policy-fractions fixed: sampled in the loss, fixed in the target and the actor",
    "fqf_frozen": "sac_fqf --fpn-learning-rate 1e-12: FQF's fractions held where the FPN starts",
    "fqf_shared": "sac_fqf --target-fractions shared: the target read at the prediction's own fractions (FQF's Algorithm 1)",
    "iqn_k32": "sac_iqn --n-policy-quantiles 32: IQN's K = 32 fractions for the actor's Q",
    "iqn_k32_n32": "sac_iqn --n-policy-quantiles 32 --n-target-quantiles 32: K = N' = 32",
}
# The rungs every rung is compared with (P(rung > it)): the decision rules name sac_qr and sac_iqn,
# and the FQF rungs' rule sac_fqf
REFERENCES = {"qr": "sac_qr", "iqn": "sac_iqn", "fqf": "sac_fqf", "sac": "sac"}
# Runs of the same code and flags made before in other folders: (rung, csv, column of the agent, agent)
REUSED = [
    ("qr", "docs/figures/hopper50k_lr3e-4/runs.csv", "algo", "sac_qr"),
    ("iqn", "docs/figures/hopper50k_lr3e-4/runs.csv", "algo", "sac_iqn"),
    ("fqf", "docs/figures/hopper50k_lr3e-4/runs.csv", "algo", "sac_fqf"),
]
SAC_REUSED = ("docs/figures/baselines/hopper/peers.csv", "sac")  # sac.py at 3e-4, seeds 1-3 (baselines.md)
# The comparisons the page's rules decide by, each written before its runs ended: (rung, the rung it is tested
# against, the side the rule asks about). A rank test, not the bootstrap: 3 or 5 runs a side are too few
# for a bootstrap interval to mean much, and the exact test over every split of the pooled scores needs no model
DECIDED = [("fqf_frozen", "iqn_fixed", "below"), ("fqf_frozen", "fqf", "above"),
           ("iqn_fixed_outside", "iqn", "above"), ("iqn_fixed_outside", "iqn_fixed", "below"),
           ("fqf_width", "fqf", "above"), ("fqf_width", "iqn_fixed", "below"),
           # issue 37: the published methods' own choices
           ("fqf_shared", "fqf", "above"), ("fqf_shared", "fqf_width", "below"),
           ("iqn_k32", "iqn", "above"), ("iqn_k32", "iqn_fixed_outside", "below"), ("iqn_k32_n32", "iqn_k32", "above")]
# every ladder run made before, as runs.csv below writes them: issue 30's rungs, then issue 37's (its own --out)
LADDER_RUNS = ["docs/figures/quantile_gap/runs.csv", "docs/figures/quantile_gap_published/runs.csv"]
# Runs whose calibration.csv read the critic at the 100-point grid, where under --fraction-sampling fixed
# it never trained (made before b39ca7b, which reads such a critic at its N fractions): left out of the
# calibration column and line, their training and eval.csv unaffected
OFF_FRACTION_CALIBRATION = {("iqn_fixed", 1), ("iqn_fixed", 2), ("iqn_fixed", 3)}
WINDOWS = [(10_000, 20_000), (20_000, 30_000), (30_000, 40_000), (40_000, 50_000)]  # the per-run table's
PER_RUN = ["losses/critic_loss", "values/q_mean", "losses/alpha", "calibration", "values/fraction_tv_from_uniform"]
SCALARS = [("losses/critic_loss", "critic loss"), ("values/q_mean", "mean predicted quantile"),
           ("losses/alpha", "alpha"), ("entropy", "policy entropy (from the alpha loss)"),
           ("calibration", "calibration: predicted Q - mean return"),
           ("values/fraction_tv_from_uniform", "FQF: fractions' TV from equal")]


def reused_scores(root: Path) -> dict:
    """{rung: {seed: score}} of the runs made before (REUSED, SAC_REUSED)."""
    found = defaultdict(dict)
    for rung, path, column, agent in REUSED:
        with open(root / path) as f:
            for row in csv.DictReader(f):
                if row[column] == agent and row["env"] == "HopperBulletEnv-v0" and row["n_quantiles"] == "7":
                    found[rung][int(row["seed"])] = float(row["score"])
    for path in LADDER_RUNS:
        if (root / path).exists():
            with open(root / path) as f:
                for row in csv.DictReader(f):
                    found[row["rung"]][int(row["seed"])] = float(row["score"])
    path, agent = SAC_REUSED
    with open(root / path) as f:
        for row in csv.DictReader(f):
            if row["agent"] == agent and row["env"] == "HopperBulletEnv-v0":
                for seed, score in enumerate(row["scores (mean of last 5)"].split(), start=1):
                    found["sac"][seed] = float(score)
    return found


RUNAWAY_WINDOW, RUNAWAY_Q, RUNAWAY_BIAS = (40_000, 50_000), 120.0, 50.0  # the page's definition of a runaway critic


def runs_away(run: dict) -> str:
    """'yes' / 'no' by the page's definition, from a run's scalars; '' when neither is logged there."""
    lo, hi = RUNAWAY_WINDOW
    means = {}
    for tag in ("values/q_mean", "calibration"):
        steps, values = run.get(tag, (np.array([]), np.array([])))
        inside = (steps > lo) & (steps <= hi)
        if inside.any():
            means[tag] = values[inside].mean()
    if not means:
        return ""
    return "yes" if means.get("values/q_mean", 0) > RUNAWAY_Q or means.get("calibration", 0) > RUNAWAY_BIAS else "no"


def pairs_won(x, y) -> float:
    """U = #{(i, j): x_i > y_j} + #{x_i = y_j} / 2, that is len(x) len(y) P(X > Y)."""
    x, y = np.asarray(x, float)[:, None], np.asarray(y, float)[None, :]
    return float((x > y).sum() + 0.5 * (x == y).sum())


def rank_test(x, y, side: str) -> tuple[int, int]:
    """The exact one-sided rank (Mann-Whitney) test of x against y: of the C(m + n, m) splits of the
    pooled scores into groups of m = len(x) and n = len(y), how many have a U (pairs_won) at least as
    far to `side` ('above': U >= the observed U, 'below': U <= it). Returns (those splits, all splits): p."""
    pooled, observed = list(x) + list(y), pairs_won(x, y)
    count = total = 0
    for chosen in itertools.combinations(range(len(pooled)), len(x)):
        rest = [v for j, v in enumerate(pooled) if j not in chosen]
        u = pairs_won([pooled[i] for i in chosen], rest)
        count += u >= observed if side == "above" else u <= observed
        total += 1
    return count, total


def scalars(run_dir: Path) -> dict:
    """{tag: (steps, values)} of a run's TensorBoard scalars, the entropy derived, the calibration bias."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    out = {}
    for tag in acc.Tags()["scalars"]:
        events = acc.Scalars(tag)
        out[tag] = (np.array([e.step for e in events]), np.array([e.value for e in events]))
    if "losses/alpha_loss" in out and "losses/alpha" in out:
        steps, loss = out["losses/alpha_loss"]
        alpha = dict(zip(*out["losses/alpha"]))
        log_alpha = np.log([alpha[s] for s in steps])
        with np.errstate(divide="ignore", invalid="ignore"):
            out["entropy"] = (steps, loss / log_alpha - ACTION_DIM)
    calibration = run_dir / "calibration.csv"
    if calibration.exists():
        with open(calibration) as f:
            rows = list(csv.DictReader(f))
        if rows:
            out["calibration"] = (np.array([int(r["step"]) for r in rows]), np.array([float(r["mean_error"]) for r in rows]))
    return out


def mean_curve(curves: list):
    """The mean over seeds on the steps every seed has: [(steps, values)] -> (steps, mean)."""
    common = sorted(set.intersection(*(set(s.tolist()) for s, _ in curves)))
    stacked = np.array([[dict(zip(s.tolist(), v))[t] for t in common] for s, v in curves])
    return np.array(common), stacked.mean(0)


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """A running mean over `window` points (the logged losses are noisy), the same length."""
    if len(values) < window:
        return values
    kernel = np.ones(window) / window
    return np.convolve(np.pad(values, (window // 2, window - 1 - window // 2), mode="edge"), kernel, mode="valid")


def fmt_interval(estimate) -> str:
    point, low, high = estimate
    return f"{point:.2f} [{low:.2f}, {high:.2f}]"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("dir", type=Path)
    p.add_argument("--out", type=Path, default=None, help="default: DIR/plots")
    p.add_argument("--reps", type=int, default=REPS, help="bootstrap resamples (default: 2000, as --plot)")
    args = p.parse_args(argv)
    out = args.out or args.dir / "plots"
    out.mkdir(parents=True, exist_ok=True)

    runs = {}  # rung -> [RunResult] of the finished runs made in DIR
    for folder in sorted(path for path in args.dir.iterdir() if path.is_dir() and path.name != "plots"):
        found = [r for r in load_runs(folder) if r.summary is not None]  # finished
        if found:
            runs[folder.name] = sorted(found, key=lambda r: r.seed)
    reused = reused_scores(ROOT)
    rungs = [r for r in RUNGS if r in runs or r in reused] + sorted(set(runs) - set(RUNGS))

    scores, rows = {}, []
    for rung in rungs:
        here = {r.seed: final_score(r, LAST_EVALS) for r in runs.get(rung, [])}
        before = {seed: s for seed, s in reused.get(rung, {}).items() if seed not in here}
        scores[rung] = {**before, **here}
        rows.append((rung, here, before))
    arrays = {rung: np.array([s for _, s in sorted(scores[rung].items())]).reshape(-1, 1) for rung in rungs}
    iqm = iqm_estimates(arrays, args.reps)
    pairs = {f"{rung},{ref}": (arrays[rung], arrays[ref]) for rung in rungs for ref in REFERENCES
             if ref in arrays and rung != ref}
    poi = improvement_estimates(pairs, args.reps)

    # every run made here, and those of LADDER_RUNS not made again, for the ladder's later sessions to join
    columns = ["rung", "algo", "seed", "first_return", "final_return", "score", "best_return", "best_step", "wall_time_s"]
    earlier = {}  # (rung, seed) -> row, of every LADDER_RUNS file
    for path in LADDER_RUNS:
        if (ROOT / path).exists():
            with open(ROOT / path) as f:
                earlier.update({(row["rung"], row["seed"]): row for row in csv.DictReader(f)
                                if int(row["seed"]) not in {r.seed for r in runs.get(row["rung"], [])}})
    earlier = list(earlier.values())
    with open(out / "runs.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        writer.writerows([row[c] for c in columns] for row in earlier)
        for rung, found in runs.items():
            for r in found:
                best = int(np.argmax(r.returns))
                writer.writerow([rung, r.algo, r.seed, f"{r.returns[0]:.4f}", f"{r.returns[-1]:.4f}",
                                 f"{final_score(r, LAST_EVALS):.4f}", f"{r.returns[best]:.4f}", int(r.steps[best]),
                                 f"{r.summary.get('wall_time', float('nan')):.0f}"])

    header = ["rung", "what", "seeds", "scores (seed: score; * made before, reused)", "IQM [95% CI]",
              *(f"P(rung > {REFERENCES[ref]}) [95% CI]" for ref in REFERENCES)]
    table = []
    for rung, here, before in rows:
        cells = " ".join(f"{seed}: {s:.1f}{'*' if seed in before else ''}" for seed, s in sorted(scores[rung].items()))
        table.append([rung, RUNGS.get(rung, rung), str(len(scores[rung])), cells, fmt_interval(iqm[rung]),
                      *(fmt_interval(poi[f"{rung},{ref}"]) if f"{rung},{ref}" in poi else "" for ref in REFERENCES)])
    with open(out / "ladder.csv", "w", newline="") as f:
        csv.writer(f).writerows([header] + table)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in table]
    decided = [["rung", "against", "the rule asks: rung", "runs", "P(rung > against): pairs won", "one-sided rank test p"]]
    for rung, other, side in DECIDED:
        if rung in scores and other in scores:
            x, y = list(scores[rung].values()), list(scores[other].values())
            won, (count, splits) = pairs_won(x, y), rank_test(x, y, side)
            decided.append([rung, other, side, f"{len(x)} v {len(y)}", f"{won:g}/{len(x) * len(y)} = {won / (len(x) * len(y)):.2f}",
                            f"{count}/{splits} = {count / splits:.3f}"])
    if len(decided) > 1:
        lines += ["", "The comparisons the rules decide by (exact one-sided rank test: the share of all splits of the "
                  "pooled scores whose pairs won are at least as far to the rule's side):", "",
                  "| " + " | ".join(decided[0]) + " |", "|" + "---|" * len(decided[0])] + \
            ["| " + " | ".join(r) + " |" for r in decided[1:]]
    (out / "ladder.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = dict(zip(rungs, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for rung, found in runs.items():
        for r in found:
            ax.plot(r.steps, r.returns, color=colors[rung], alpha=0.25, lw=0.8)
        steps, mean = mean_curve([(r.steps, r.returns) for r in found])
        ax.plot(steps, mean, color=colors[rung], lw=2, label=f"{rung} (seeds {', '.join(str(r.seed) for r in found)})")
    ax.set(xlabel="environment step", ylabel="evaluation return (5 episodes)",
           title="SAC, HopperBulletEnv-v0, N = 7, learning rate 3e-4")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=120)
    plt.close(fig)

    logged = {rung: [scalars(r.path) for r in found] for rung, found in runs.items()}
    for rung, found in runs.items():
        for r, run in zip(found, logged[rung]):
            if (rung, r.seed) in OFF_FRACTION_CALIBRATION:
                run.pop("calibration", None)
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    for ax, (tag, label) in zip(axes.flat, SCALARS):
        for rung, per_run in logged.items():
            curves = [run[tag] for run in per_run if tag in run and len(run[tag][0])]
            if curves:
                steps, mean = mean_curve(curves)
                window = 1 if tag == "calibration" else 20
                ax.plot(steps, smooth(mean, window), color=colors[rung], label=rung)
        ax.set(title=label, xlabel="environment step")
        if tag in ("losses/critic_loss", "losses/alpha"):
            ax.set_yscale("log")
    if axes.flat[0].lines:
        axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "mechanisms.png", dpi=120)
    plt.close(fig)

    # the mechanisms at a glance: each over the last 10k steps, mean over seeds
    mech_header = ["rung", "runs"] + [label for _, label in SCALARS]
    mech_rows = []
    for rung, per_run in logged.items():
        cells = []
        for tag, _ in SCALARS:
            values = [run[tag][1][run[tag][0] > 40_000].mean() for run in per_run if tag in run and (run[tag][0] > 40_000).any()]
            cells.append(f"{np.mean(values):.3g}" if values else "")
        mech_rows.append([rung, str(len(per_run))] + cells)
    lines = ["| " + " | ".join(mech_header) + " |", "|" + "---|" * len(mech_header)] + \
        ["| " + " | ".join(r) + " |" for r in mech_rows]
    labels = dict(SCALARS)
    run_header = ["run"] + [labels[tag] for tag in PER_RUN]
    run_rows = []
    for rung, found in runs.items():
        for r, run in zip(found, logged[rung]):
            cells = []
            for tag in PER_RUN:
                steps, values = run.get(tag, (np.array([]), np.array([])))
                means = [values[(steps > lo) & (steps <= hi)].mean() if ((steps > lo) & (steps <= hi)).any() else np.nan
                         for lo, hi in WINDOWS]
                cells.append(" ".join(f"{m:.3g}" for m in means) if len(steps) else "")
            run_rows.append([f"{rung} seed {r.seed}"] + cells + [runs_away(run)])
    run_header.append(f"runs away (over {RUNAWAY_WINDOW[0] + 1}-{RUNAWAY_WINDOW[1]}: mean quantile > {RUNAWAY_Q:g} or calibration bias > {RUNAWAY_BIAS:g})")
    run_lines = ["| " + " | ".join(run_header) + " |", "|" + "---|" * len(run_header)] + \
        ["| " + " | ".join(r) + " |" for r in run_rows]
    (out / "mechanisms.md").write_text(
        "Each the mean over steps 40001-50000, then over the rung's runs made here (calibration: not the runs of "
        "OFF_FRACTION_CALIBRATION, read off their critic's fractions).\n\n" + "\n".join(lines) + "\n\n"
        "Per run, the mean over each 10k steps from 10k to 50k:\n\n" + "\n".join(run_lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
