"""The statistics of bench/plots/plot.py: over seeds (a curve's mean and std on the steps every seed has,
mean and std of a value, Spearman's rank correlation), and rliable's (Agarwal et al. 2021, "Deep RL
at the edge of the statistical precipice"): the score matrices per environment and across
environments (min-max normalised), the interquartile mean, performance profiles and the
probability of improvement, each with its stratified bootstrap 95% interval, seeded entry by entry.
"""

from collections import defaultdict

import numpy as np

from bench.plots.runs import BASES, STRATEGIES, algo_order, final_score, n_order  # noqa: E402

ALL_ENVS = "all_envs"  # the file prefix and table label of the aggregate across environments


# ---------------------------------------------------------------------------------------------
# Over seeds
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
    """Mean and std (numpy's, ddof=0) of the values, as floats."""
    values = np.asarray(values, dtype=float)
    return float(values.mean()), float(values.std())


def spearman(x, y) -> float:
    """Spearman's rank correlation of two equally long samples (ranks 0..n-1; ties broken by order)."""
    rx, ry = (np.argsort(np.argsort(np.asarray(v, dtype=float), kind="stable")) for v in (x, y))
    return float(np.corrcoef(rx, ry)[0, 1])


# ---------------------------------------------------------------------------------------------
# rliable
# ---------------------------------------------------------------------------------------------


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
        for key in sorted({k for env in envs for k in per_env[env]}, key=lambda k: (algo_order(k[0]), n_order(k[1]))):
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


def aggregate_name(runs: int) -> str:
    """What rliable's IQM of `runs` runs is: it trims floor(runs / 4) from each end, so below 4 runs
    none, and it is their mean (its stratified 95% interval, for 3 runs, [lowest, highest])."""
    return "IQM" if runs >= 4 else "mean"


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
        for n in sorted({n for _, n in scores if n is not None}):
            for i, x in enumerate(order):
                for y in order[i + 1:]:
                    kx, ky = (f"{base}_{x}", n), (f"{base}_{y}", n)
                    if kx in scores and ky in scores:
                        yield base, n, f"{base}_{x},{base}_{y}", (scores[kx], scores[ky])


def baseline_pairs(scores: dict):
    """(base, N, '<base>_<s>,<base>', (scores_x, scores_y)) for each distributional agent at each N
    against its expected-value sibling (base, None), where both exist: P(distributional > expected value)."""
    for base in BASES:
        if (base, None) not in scores:
            continue
        for n in sorted({n for _, n in scores if n is not None}):
            for s in STRATEGIES:
                if (f"{base}_{s}", n) in scores:
                    yield base, n, f"{base}_{s},{base}", (scores[f"{base}_{s}", n], scores[base, None])


def improvements_per_n(pairs: list, reps: int) -> dict:
    """improvement_estimates of strategy_pairs' and baseline_pairs' pairs, N by N: {(N, 'x,y'):
    (point, low, high)} (one pair's name recurs at every N)."""
    estimates = {}
    for n in sorted({n for _, n, _, _ in pairs}):
        at_n = improvement_estimates({name: xy for _, m, name, xy in pairs if m == n}, reps)
        estimates.update({(n, name): value for name, value in at_n.items()})
    return estimates
