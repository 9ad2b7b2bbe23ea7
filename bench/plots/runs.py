"""Reading a sweep for bench/plots/plot.py: its run folders as RunResult (config.json, eval.csv,
calibration.csv, summary.json), the grid of algorithms (base algorithm x fraction strategy, and each
base's expected-value agent, which has no N: n_quantiles None), a run's scores (the mean of its last
evaluations and calibrations), and which runs asked for have not finished.

A run's setting (its noise, forced-fraction and risk flags) is utils.naming.setting_label of its
config.json: the spelling of its run folder's name.
"""

import csv
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.paths import algos_on_path

algos_on_path()  # utils.naming (no torch: it imports tasks.stochastic alone)
from utils.naming import setting_label  # noqa: E402

BASES = {"td3": "TD3", "sac": "SAC"}
STRATEGIES = {"qr": "fixed (QR)", "iqn": "sampled (IQN)", "fqf": "learned (FQF)"}
EXPECTED_VALUE = "expected value"  # what the figures call a base algorithm's own agent (td3, sac): no quantiles
NO_N = "-"  # how the tables write the N of a run without one
# <env>__<algo>__N<n>__s<seed>, or <env>__<algo>__s<seed> for a run without N (the algorithm never "N<n>")
RUN_NAME = re.compile(r"^(?P<env>.+)__(?P<algo>(?!N\d+__s\d+$)[^_].*?)(?:__N(?P<n>\d+))?__s(?P<seed>\d+)$")


@dataclass
class RunResult:
    """One run folder: its key, its evaluation curve, and, when finished, its summary."""

    env: str
    algo: str
    n_quantiles: int | None  # None: an expected-value agent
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
        """The sweep's folder name of the run (bench/sweep/sweep.py's Run.name)."""
        env = self.env.replace(":", "_").replace("/", "_")
        return f"{env}__{self.algo}{n_part(self.n_quantiles)}__s{self.seed}"

    @property
    def task(self) -> str:
        """What the figures and tables call its environment: the env, and its setting when not the
        default, so that runs of different settings are never drawn or aggregated together."""
        return f"{self.env}__{self.setting}" if self.setting else self.env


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
            n = config.get("n_quantiles")  # an expected-value agent's config has none
            key = (config["env"], config["algo"], None if n is None else int(n), int(config["seed"]))
            setting = setting_label(config)
        elif match:
            n = None if match["n"] is None else int(match["n"])
            key, setting = (match["env"], match["algo"], n, int(match["seed"])), ""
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
    """'sac_fqf' -> ('sac', 'fqf'); 'sac' -> ('sac', None), the expected-value agent; (None, None) for
    a name outside the grid."""
    if algo in BASES:
        return algo, None
    base, _, strategy = algo.partition("_")
    return (base, strategy) if base in BASES and strategy in STRATEGIES else (None, None)


def algo_order(algo: str):
    """The tables' and figures' order: TD3 before SAC, each its expected-value agent, then QR, IQN,
    FQF; others last."""
    base, strategy = split_algo(algo)
    if base is None:
        return (2, 0, algo)
    return (list(BASES).index(base), -1 if strategy is None else list(STRATEGIES).index(strategy), algo)


def n_order(n):
    """A sort key of N that takes None (no N: first)."""
    return (n is not None, n or 0)


def n_part(n) -> str:
    """The N part of a run folder's or figure's name: '__N7'; '' without N (utils.naming.run_name)."""
    return "" if n is None else f"__N{n}"


def n_cell(n):
    """N in a table: the number, or NO_N for a run without one."""
    return NO_N if n is None else n


def algo_label(algo: str, n=None) -> str:
    """A curve's or entry's name: 'sac_qr N = 7'; 'sac (expected value)' for an expected-value agent."""
    if n is None:
        return f"{algo} ({EXPECTED_VALUE})" if split_algo(algo) == (algo, None) else algo
    return f"{algo} N = {n}"


def final_score(run: RunResult, last_evals: int) -> float:
    """A run's score: the mean of its last `last_evals` evaluations (the last one alone is noisier)."""
    return float(np.mean(run.returns[-last_evals:]))


def calibration_score(run: RunResult, last_evals: int) -> float:
    """A run's calibration: the mean W1 of its last `last_evals` calibrations (each from another s0)."""
    return float(np.mean(run.calibration_w1[-last_evals:]))


def calibrated(runs: list) -> bool:
    """Every run has calibration.csv rows."""
    return all(len(r.calibration_w1) for r in runs)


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
    envs, algos, seeds = (sorted({getattr(run, k) for run in runs}) for k in ("env", "algo", "seed"))
    ns = sorted({run.n_quantiles for run in runs if run.n_quantiles is not None})
    # an algorithm whose runs have no N (an expected-value agent) is asked for once per env and seed
    ns_of = {a: ns if any(r.n_quantiles is not None for r in runs if r.algo == a) else [None] for a in algos}
    # (an env read from config.json and the same one read from a folder's name, ':' as '_': one name)
    return list(dict.fromkeys(f"{e.replace(':', '_').replace('/', '_')}__{a}{n_part(n)}__s{s}"
                              for e in envs for a in algos for n in ns_of[a] for s in seeds))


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
