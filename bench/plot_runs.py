"""Reading a sweep for bench/plot.py: its run folders as RunResult (config.json, eval.csv,
calibration.csv, summary.json), the grid of algorithms (base algorithm x fraction strategy), a run's
scores (the mean of its last evaluations and calibrations), and which runs asked for have not finished.

A run's setting (its noise, forced-fraction and risk flags) is utils.naming.setting_label of its
config.json: the spelling of its run folder's name.
"""

import csv
import json
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ALGOS_DIR = Path(__file__).resolve().parent.parent / "algos"
if str(ALGOS_DIR) not in sys.path:  # utils.naming (no torch: it imports tasks.stochastic alone)
    sys.path.append(str(ALGOS_DIR))

from utils.naming import setting_label  # noqa: E402

BASES = {"td3": "TD3", "sac": "SAC"}
STRATEGIES = {"qr": "fixed (QR)", "iqn": "sampled (IQN)", "fqf": "learned (FQF)"}
RUN_NAME = re.compile(r"^(?P<env>.+)__(?P<algo>[^_].*?)__N(?P<n>\d+)__s(?P<seed>\d+)$")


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
    """The tables' and figures' order: TD3 before SAC, QR before IQN before FQF, others last."""
    base, strategy = split_algo(algo)
    if base is None:
        return (2, 0, algo)
    return (list(BASES).index(base), list(STRATEGIES).index(strategy), algo)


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
