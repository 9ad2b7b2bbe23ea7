"""Tests of benchmark.sh: the run matrix, local sweeps (interrupted, failing), SLURM, and --plot.

The sweeps are real: tiny runs of the real scripts (a few hundred steps of HopperBulletEnv-v0 with
32-unit networks), so each run takes seconds, most of it starting Python. The SLURM test needs a
SLURM cluster: it uses a running one, or starts a single-node one on localhost with
tests/slurm/start_slurm.sh (root and Debian's slurm-wlm and munge), and skips where it can't.
"""

import csv
import importlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import load_bench, write_run_folder

REPO_ROOT = Path(__file__).resolve().parent.parent
BENCHMARK = REPO_ROOT / "benchmark.sh"

DISTRIBUTIONAL = ["td3_qr", "td3_iqn", "td3_fqf", "sac_qr", "sac_iqn", "sac_fqf"]
BASELINES = ["td3", "sac"]  # the expected-value agents: no N
ALL_ALGOS = DISTRIBUTIONAL + BASELINES
PAPER_ENVS = ["AntBulletEnv-v0", "HopperBulletEnv-v0", "HumanoidBulletEnv-v0"]
ENV = "HopperBulletEnv-v0"
STEPS, EVAL_FREQ = 200, 100
# A tiny sweep: every evaluation and checkpoint of a real run, in seconds.
TINY = ["--envs", ENV, "--total-timesteps", str(STEPS), "--eval-freq", str(EVAL_FREQ), "--eval-episodes", "1"]
TINY_SCRIPT_FLAGS = ["--", "--hidden-dim", "32", "--batch-size", "32", "--learning-starts", "50",
                     "--checkpoint-freq", "100", "--no-compile", "--calibration-episodes", "0"]
TIMEOUT_S = 300


def benchmark(*args, timeout=TIMEOUT_S, **kwargs) -> subprocess.CompletedProcess:
    """./benchmark.sh ARGS with this interpreter; the CompletedProcess, text output."""
    # few bootstrap resamples: --plot's rliable intervals are checked for what they are, not how tight
    env = {**os.environ, "PYTHON": sys.executable, "RLIABLE_REPS": "200", **kwargs.pop("env", {})}
    return subprocess.run(["bash", str(BENCHMARK), *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=timeout, **kwargs)


def dry_run(*args) -> list:
    """The commands --dry-run prints, each split into its words."""
    proc = benchmark("--dry-run", *args)
    assert proc.returncode == 0, proc.stderr
    return [line.split() for line in proc.stdout.splitlines() if not line.startswith("#")]


def flag(cmd: list, name: str) -> str:
    return cmd[cmd.index(name) + 1]


def run_name(env, algo, n, seed) -> str:
    """A sweep's run folder; n None (or a table's "-") for an expected-value agent: no N part."""
    return f"{env}__{algo}__s{seed}" if n in (None, "-") else f"{env}__{algo}__N{n}__s{seed}"


def read_eval(path: Path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [int(r["step"]) for r in rows], [float(r["mean_return"]) for r in rows]


def failing_interpreter(path: Path, run_args: str) -> Path:
    """An interpreter for --python that fails at once (exit 1, an error line) the run whose
    command contains `run_args`, and runs every other with this Python."""
    path.write_text("#!/bin/bash\n"
                    f'if [[ " $* " == *"{run_args} "* ]]; then echo "error: failure forced by the test" >&2; exit 1; fi\n'
                    f'exec "{sys.executable}" "$@"\n')
    path.chmod(0o755)
    return path


def assert_complete(run_dir: Path, steps=STEPS):
    """A finished run folder: every output, evaluations at every EVAL_FREQ steps, none twice."""
    for name in ["config.json", "eval.csv", "model.pt", "summary.json", "run.log"]:
        assert (run_dir / name).exists(), f"{run_dir.name} has no {name}"
    assert list(run_dir.glob("events.out.tfevents.*")), f"{run_dir.name} has no TensorBoard events"
    assert not (run_dir / "failed.json").exists(), (run_dir / "failed.json").read_text()
    eval_steps, _ = read_eval(run_dir / "eval.csv")
    assert eval_steps == list(range(EVAL_FREQ, steps + 1, EVAL_FREQ)), f"{run_dir.name}: {eval_steps}"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["steps"] == steps


# ---------------------------------------------------------------------------------------------
# The run matrix (--dry-run): fast
# ---------------------------------------------------------------------------------------------


def test_default_is_the_papers_sweep():
    # the six distributional agents at N = 7, 51, 100 and the two expected-value ones once
    cmds = dry_run()
    assert len(cmds) == 6 * 3 * 3 * 10 + 2 * 3 * 10
    names = [flag(c, "--run-name") for c in cmds]
    assert len(set(names)) == len(names)
    assert {Path(c[1]).stem for c in cmds} == set(ALL_ALGOS)
    assert {flag(c, "--env") for c in cmds} == set(PAPER_ENVS)
    assert {flag(c, "--n-quantiles") for c in cmds if Path(c[1]).stem in DISTRIBUTIONAL} == {"7", "51", "100"}
    assert {flag(c, "--seed") for c in cmds} == {str(s) for s in range(1, 11)}
    for c in cmds:
        assert (flag(c, "--total-timesteps"), flag(c, "--eval-freq"), flag(c, "--eval-episodes")) == ("1000000", "1000", "5")
        assert "--resume" in c and "--no-progress" in c
        algo, seed = Path(c[1]).stem, flag(c, "--seed")
        n = None if algo in BASELINES else flag(c, "--n-quantiles")
        assert ("--n-quantiles" in c) == (algo in DISTRIBUTIONAL)
        assert flag(c, "--run-name") == run_name(flag(c, "--env"), algo, n, seed)
    for algo in BASELINES:  # once per environment and seed
        runs = sorted((flag(c, "--env"), int(flag(c, "--seed"))) for c in cmds if Path(c[1]).stem == algo)
        assert runs == sorted((env, seed) for env in PAPER_ENVS for seed in range(1, 11))


def test_flags_narrow_the_sweep(tmp_path):
    cmds = dry_run("--algos", "sac_qr sac_fqf", "--envs", ENV, "--n-quantiles", "7 51 100", "--seeds", "3",
                   "--total-timesteps", "5000", "--output-dir", tmp_path, "--jobs", "2", "--", "--hidden-dim", "64")
    expected = {run_name(ENV, a, n, s) for a in ["sac_qr", "sac_fqf"] for n in [7, 51, 100] for s in [1, 2, 3]}
    assert {flag(c, "--run-name") for c in cmds} == expected and len(cmds) == 18
    cores = len(os.sched_getaffinity(0))
    for c in cmds:
        assert Path(flag(c, "--output-dir")) == tmp_path
        assert flag(c, "--total-timesteps") == "5000"
        assert flag(c, "--threads") == str(max(1, cores // 2))
        assert c[-2:] == ["--hidden-dim", "64"]  # flags after -- go to the scripts, last
    assert not any(tmp_path.iterdir()), "--dry-run must write nothing"
    cmds = dry_run("--algos", "td3_qr", "--envs", ENV, "--n-quantiles", "7", "--seeds", "11-13 20")
    seeds = {flag(c, "--seed") for c in cmds}
    assert seeds == {"11", "12", "13", "20"}


def test_dry_run_skips_finished_runs(tmp_path):
    finished = tmp_path / run_name(ENV, "td3_qr", 7, 2)
    finished.mkdir()
    (finished / "summary.json").write_text("{}")
    (tmp_path / run_name(ENV, "td3_qr", 7, 1)).mkdir()  # started, not finished: runs again (resumes)
    cmds = dry_run("--algos", "td3_qr", "--envs", ENV, "--n-quantiles", "7", "--seeds", "3", "--output-dir", tmp_path)
    assert [flag(c, "--seed") for c in cmds] == ["1", "3"]


def test_slurm_dry_run_prints_the_array(tmp_path):
    proc = benchmark("--dry-run", "--slurm", "--algos", "td3_qr sac_qr sac", "--envs", ENV, "--n-quantiles", "7 51",
                     "--seeds", "2", "--output-dir", tmp_path, "--partition", "gpu", "--time", "24:00:00",
                     "--cpus-per-task", "4", "--gpus", "1", "--account", "rl", "--array-parallel", "3")
    assert proc.returncode == 0, proc.stderr
    sbatch, *cmds = proc.stdout.splitlines()
    assert sbatch.startswith("# sbatch ")
    for option in ["--array=0-9%3", "--partition=gpu", "--time=24:00:00", "--cpus-per-task=4", "--gpus=1",
                   "--account=rl", str(REPO_ROOT / "bench" / "sweep" / "slurm_job.sh"), "--slurm-task"]:
        assert option in sbatch.split(), option
    assert len(cmds) == 10 and all(flag(c.split(), "--threads") == "4" for c in cmds)  # 2 x 2 x 2, sac once a seed


def test_user_errors(tmp_path, assert_error_exit):
    assert_error_exit(benchmark("--seeds", "0", "--dry-run"), code=2)
    assert_error_exit(benchmark("--n-quantiles", "7 x", "--dry-run"), code=2)
    assert "no_such_algo.py" in assert_error_exit(benchmark("--algos", "no_such_algo", "--output-dir", tmp_path), code=2)
    # one folder never mixes settings: a sweep (all finished: nothing runs) records them ...
    done = tmp_path / run_name(ENV, "td3_qr", 7, 1)
    done.mkdir()
    (done / "summary.json").write_text("{}")
    sweep = ["--algos", "td3_qr", "--envs", ENV, "--n-quantiles", "7", "--seeds", "1", "--output-dir", tmp_path]
    proc = benchmark(*sweep)
    assert proc.returncode == 0 and "1 finished already, 0 to run" in proc.stdout, proc.stdout + proc.stderr
    # ... and a sweep with other settings into the same folder is refused
    assert "other settings" in assert_error_exit(benchmark(*sweep, "--eval-freq", "5"), code=2)
    # a smaller total than the folder's runs is refused too (a larger one continues them)
    assert "is fewer" in assert_error_exit(benchmark(*sweep, "--total-timesteps", "5"), code=2)


# ---------------------------------------------------------------------------------------------
# The expected-value baselines in the sweep: no N
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sweep_module():
    """bench/sweep/sweep.py, imported (its Run, Settings, EXPECTED_VALUE)."""
    return load_bench("sweep.sweep")


def test_baselines_run_once_per_env_and_seed(tmp_path):
    envs, ns, seeds = [ENV, "Pendulum-v1"], ["7", "51", "100"], [1, 2, 3]
    cmds = dry_run("--algos", "td3 sac_qr sac", "--envs", " ".join(envs), "--n-quantiles", " ".join(ns),
                   "--seeds", "3", "--output-dir", tmp_path)
    by_algo = {a: [c for c in cmds if Path(c[1]).stem == a] for a in ["td3", "sac_qr", "sac"]}
    assert len(by_algo["sac_qr"]) == 2 * 3 * 3 and len(cmds) == 2 * 3 * 3 + 2 * 2 * 3
    for algo in BASELINES:
        assert sorted((flag(c, "--env"), int(flag(c, "--seed"))) for c in by_algo[algo]) == [
            (e, s) for e in sorted(envs) for s in seeds]
        for c in by_algo[algo]:
            assert not any(arg.startswith("--n-quantiles") for arg in c), c  # the script would refuse it
            assert flag(c, "--run-name") == f"{flag(c, '--env')}__{algo}__s{flag(c, '--seed')}"
    # the order: environment-major, the baseline where --algos puts it
    assert [Path(c[1]).stem for c in cmds[:3 + 9 + 3]] == ["td3"] * 3 + ["sac_qr"] * 9 + ["sac"] * 3
    # a baseline alone: one run per env and seed whatever --n-quantiles says
    assert len(dry_run("--algos", "sac", "--envs", ENV, "--n-quantiles", "7 51", "--seeds", "2")) == 2


def test_sweep_names_its_folders_as_utils_naming_does(sweep_module, plot_runs):
    from utils.naming import run_name as script_run_name

    for algo, n in [("sac_qr", 7), ("sac", None), ("td3", None)]:
        for env in [ENV, "tasks.risky:RiskyChoice-v0"]:
            config = {"env": env, "seed": 3, **({} if n is None else {"n_quantiles": n})}  # a baseline's has none
            script = script_run_name(config, algo, 1234)
            assert script.endswith("__1234")
            name = sweep_module.Run(env, algo, n, 3).name
            assert name == script[:-len("__1234")]  # the script's default name, without the time stamp
            assert plot_runs.RunResult(env, algo, n, 3, Path(".")).name == name  # --plot's, for missing.txt
            match = plot_runs.RUN_NAME.match(name)  # a folder without config.json is read back from its name
            assert (match["algo"], match["n"], match["seed"]) == (algo, None if n is None else str(n), "3")
    assert sweep_module.Run(ENV, "sac", None, 1).name == f"{ENV}__sac__s1"


def test_expected_value_scripts_are_those_that_refuse_quantiles(sweep_module):
    from tests.conftest import load_algo

    refusing = {name for name in ALL_ALGOS if "--n-quantiles" in getattr(load_algo(name).Args, "REFUSED", {})}
    assert refusing == sweep_module.EXPECTED_VALUE == set(BASELINES)
    for name in BASELINES:
        assert set(load_algo(name).Args.REFUSED) == sweep_module.QUANTILE_FLAGS


def test_quantile_flags_for_every_script_are_refused_with_a_baseline(tmp_path, assert_error_exit):
    sweep = ["--dry-run", "--envs", ENV, "--seeds", "1", "--output-dir", tmp_path]
    line = assert_error_exit(benchmark(*sweep, "--algos", "sac_qr sac", "--", "--kappa", "2"), code=2)
    assert "--kappa" in line and "sac" in line
    line = assert_error_exit(benchmark(*sweep, "--algos", "td3 sac", "--", "--risk=cvar", "--n-quantiles", "5"), code=2)
    assert "--risk, --n-quantiles" in line and "td3 and sac" in line
    # without a baseline they go to the distributional scripts as before; --risk neutral is harmless
    assert [flag(c, "--kappa") for c in dry_run(*sweep[1:], "--algos", "sac_qr", "--n-quantiles", "7", "--", "--kappa", "2")] == ["2"]
    assert len(dry_run(*sweep[1:], "--algos", "sac", "--", "--risk", "neutral")) == 1


def test_baseline_runs_are_skipped_when_finished_and_recorded_in_sweep_json(tmp_path):
    sweep = ["--algos", "sac_qr sac", "--envs", ENV, "--n-quantiles", "7", "--seeds", "2", "--output-dir", tmp_path]
    names = [run_name(ENV, "sac_qr", 7, 1), run_name(ENV, "sac_qr", 7, 2), run_name(ENV, "sac", None, 1),
             run_name(ENV, "sac", None, 2)]
    (tmp_path / names[2]).mkdir()
    (tmp_path / names[2] / "summary.json").write_text("{}")
    (tmp_path / names[3]).mkdir()  # started: resumes
    assert [flag(c, "--run-name") for c in dry_run(*sweep)] == names[:2] + names[3:]
    for name in names:  # everything finished: a real sweep runs nothing, and records the runs
        (tmp_path / name).mkdir(exist_ok=True)
        (tmp_path / name / "summary.json").write_text("{}")
    proc = benchmark(*sweep)
    assert proc.returncode == 0 and "4 runs: 4 finished already, 0 to run" in proc.stdout, proc.stdout + proc.stderr
    assert json.loads((tmp_path / "sweep.json").read_text())["runs"] == names


def recording_interpreter(path: Path, record: Path) -> Path:
    """An interpreter for --python that records its arguments and finishes the run at once (its
    run folder, --output-dir/--run-name, gets a summary.json)."""
    path.write_text("#!/bin/bash\n"
                    f'echo "$*" >> "{record}"\n'
                    'args=("$@"); for ((i = 0; i < $#; i++)); do\n'
                    '  [[ ${args[i]} == --output-dir ]] && out=${args[i+1]}; [[ ${args[i]} == --run-name ]] && name=${args[i+1]}\n'
                    'done\nmkdir -p "$out/$name" && echo "{}" > "$out/$name/summary.json"\n')
    path.chmod(0o755)
    return path


def test_slurm_manifest_of_a_baseline_runs_it_without_n(tmp_path):
    # --slurm writes the manifest (a stand-in sbatch on PATH answers with a job id), and an array
    # task (bench/sweep/sweep.py --slurm-task, as bench/sweep/slurm_job.sh calls it) runs the baseline from it
    bin_dir, out, record = tmp_path / "bin", tmp_path / "sweep", tmp_path / "record.txt"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text("#!/bin/bash\necho 4242\n")
    (bin_dir / "sbatch").chmod(0o755)
    python = recording_interpreter(bin_dir / "python", record)
    env = {"PATH": f"{bin_dir}:{os.environ['PATH']}"}
    proc = benchmark("--slurm", "--algos", "sac_qr sac", "--envs", ENV, "--n-quantiles", "7", "--seeds", "1",
                     "--output-dir", out, "--python", python, env=env)
    assert proc.returncode == 0 and "submitted job array 4242: 2 tasks" in proc.stdout, proc.stdout + proc.stderr
    manifest, = (out / "slurm").glob("array-*.json")
    runs = json.loads(manifest.read_text())["runs"]
    assert runs == [{"env": ENV, "algo": "sac_qr", "n_quantiles": 7, "seed": 1},
                    {"env": ENV, "algo": "sac", "n_quantiles": None, "seed": 1}]
    task = subprocess.run([sys.executable, str(REPO_ROOT / "bench" / "sweep" / "sweep.py"), "--slurm-task", str(manifest)],
                          capture_output=True, text=True, timeout=60,
                          env={**os.environ, "SLURM_ARRAY_TASK_ID": "1", "SLURM_CPUS_PER_TASK": "2"})
    name = run_name(ENV, "sac", None, 1)
    assert task.returncode == 0 and f"task 1: {name}" in task.stdout and f"{name}: finished" in task.stdout, task.stdout + task.stderr
    args = record.read_text().split()
    assert Path(args[0]).name == "sac.py" and "--n-quantiles" not in args and flag(args, "--run-name") == name
    assert flag(args, "--threads") == "2"


# ---------------------------------------------------------------------------------------------
# A tiny real sweep, interrupted and run again: 2 algorithms x 1 env x 2 N x 2 seeds, and the
# expected-value sac once per seed (10 runs, each a process; --plot's tests below read all three agents)
# ---------------------------------------------------------------------------------------------

SWEEP_ALGOS, SWEEP_NS, SWEEP_SEEDS = ["td3_qr", "sac_qr", "sac"], [7, 51], [1, 2]
# longer than TINY's runs: a run found with its first checkpoint (step 100) has 500 steps to go, so the
# interrupt reaches it midway even on a fast machine (with 200 steps it could finish first: CI did)
SWEEP_STEPS = 600
SWEEP_GROUPS = [(a, n) for a in SWEEP_ALGOS for n in ([None] if a in BASELINES else SWEEP_NS)]  # (algo, N)
SWEEP_RUNS = [run_name(ENV, a, n, s) for a, n in SWEEP_GROUPS for s in SWEEP_SEEDS]


def sweep_args(output_dir):
    return ["--algos", " ".join(SWEEP_ALGOS), "--n-quantiles", " ".join(map(str, SWEEP_NS)),
            "--seeds", str(len(SWEEP_SEEDS)), *TINY, "--total-timesteps", str(SWEEP_STEPS), "--output-dir", output_dir,
            "--jobs", "2", *TINY_SCRIPT_FLAGS]


FAILS_FIRST = run_name(ENV, "td3_qr", 7, 2)  # fails in the first, interrupted sweep


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """The tiny sweep, interrupted (SIGINT, as Ctrl-C) while some runs have finished and another has
    a checkpoint, then the same command again to the end. In the first sweep the run FAILS_FIRST
    fails. Returns what each step saw."""
    out = tmp_path_factory.mktemp("sweep")
    python = failing_interpreter(tmp_path_factory.mktemp("bin") / "python",
                                 "td3_qr.py --env HopperBulletEnv-v0 --n-quantiles 7 --seed 2")
    env = {**os.environ, "PYTHON": sys.executable}
    first = subprocess.Popen(["bash", str(BENCHMARK), "--python", str(python), *map(str, sweep_args(out))],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    deadline = time.time() + TIMEOUT_S
    while time.time() < deadline and first.poll() is None:
        finished = [n for n in SWEEP_RUNS if (out / n / "summary.json").exists()]
        midway = [n for n in SWEEP_RUNS if (out / n / "checkpoint.pt").exists() and n not in finished]
        if len(finished) >= 2 and midway:
            break
        time.sleep(0.05)
    assert first.poll() is None, "the sweep ended before it could be interrupted midway"
    first.send_signal(signal.SIGINT)
    first_output, _ = first.communicate(timeout=60)
    before = {n: ((out / n / "summary.json").stat().st_mtime_ns, (out / n / "run.log").read_text())
              for n in SWEEP_RUNS if (out / n / "summary.json").exists()}
    midway = [n for n in SWEEP_RUNS if (out / n / "checkpoint.pt").exists() and n not in before]
    assert midway, "no run was stopped midway"
    second = benchmark(*sweep_args(out))
    return {"dir": out, "first": first, "first_output": first_output, "finished_before": before,
            "midway": midway, "second": second}


def test_interrupted_sweep_stops_cleanly(tiny_sweep):
    assert tiny_sweep["first"].returncode == 130, tiny_sweep["first_output"]
    assert "interrupted" in tiny_sweep["first_output"]
    assert "run the same command again" in tiny_sweep["first_output"]
    for name in tiny_sweep["midway"]:  # the runs stopped midway kept a checkpoint and are not "failed"
        assert not (tiny_sweep["dir"] / name / "failed.json").exists()
    # the failed run was reported, and the sweep went on: runs after it in order finished
    assert f"FAILED {FAILS_FIRST} (exit 1: error: failure forced by the test)" in tiny_sweep["first_output"]
    first_started = run_name(ENV, "td3_qr", 7, 1)  # the only run started before the failure
    assert [name for name in tiny_sweep["finished_before"] if name != first_started]


def test_rerun_finishes_everything_and_redoes_nothing(tiny_sweep):
    out, second, before = tiny_sweep["dir"], tiny_sweep["second"], tiny_sweep["finished_before"]
    assert second.returncode == 0, second.stdout + second.stderr
    assert f"{len(before)} finished already, {len(SWEEP_RUNS) - len(before)} to run" in second.stdout
    for name in SWEEP_RUNS:
        assert_complete(out / name, SWEEP_STEPS)
    for name, (mtime, log) in before.items():  # finished runs: not started again, outputs untouched
        assert (out / name / "summary.json").stat().st_mtime_ns == mtime
        assert (out / name / "run.log").read_text() == log
        assert name not in second.stdout
    for name in tiny_sweep["midway"]:  # runs stopped midway: resumed from their checkpoint
        assert f"resumed {name}" in second.stdout
        log = (out / name / "run.log").read_text()
        assert "stopped by the sweep (interrupted)" in log and "resume from checkpoint.pt" in log
    assert json.loads((out / "sweep.json").read_text())["runs"] == SWEEP_RUNS
    # the run that failed the first time was tried again, finished, and lost its failed.json
    log = (out / FAILS_FIRST / "run.log").read_text()
    assert "error: failure forced by the test" in log and log.count("=== ") == 4  # 2 tries: start, end


def test_failed_run_is_reported_and_the_rest_finish(tmp_path):
    failed, other = run_name(ENV, "td3_qr", 7, 1), run_name(ENV, "td3_qr", 7, 2)
    python = failing_interpreter(tmp_path / "python", "--seed 1")
    out = tmp_path / "sweep"
    sweep = ["--algos", "td3_qr", "--n-quantiles", "7", "--seeds", "2", *TINY, "--output-dir", out,
             "--jobs", "1", "--threads", "1", "--python", python, *TINY_SCRIPT_FLAGS]
    proc = benchmark(*sweep)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert f"FAILED {failed} (exit 1: error: failure forced by the test)" in proc.stdout
    assert f"failed: {failed}, log {out / failed / 'run.log'}" in proc.stdout
    record = json.loads((out / failed / "failed.json").read_text())
    assert record["exit_code"] == 1 and "error: failure forced by the test" in record["log_tail"]
    assert "error: failure forced by the test" in (out / failed / "run.log").read_text()
    assert_complete(out / other)  # started after the failure (one run at a time), and finished
    # the next sweep tries the failed run again (it fails again), and only it
    again = benchmark(*sweep)
    assert again.returncode == 1 and "1 finished already, 1 to run" in again.stdout, again.stdout + again.stderr
    assert (out / failed / "run.log").read_text().count("error: failure forced by the test") == 2


# ---------------------------------------------------------------------------------------------
# --plot on the tiny sweep
# ---------------------------------------------------------------------------------------------


def read_csv_rows(path: Path) -> list:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_plot_writes_figures_and_tables_that_match_the_runs(tiny_sweep, tmp_path):
    out = tmp_path / "plots"
    proc = benchmark("--plot", tiny_sweep["dir"], "--out", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    figures = {
        *(f"{ENV}__{base}__N{n}__fractions.png" for base in ["td3", "sac"] for n in SWEEP_NS),
        *(f"{ENV}__{algo}__resolutions.png" for algo in SWEEP_ALGOS if algo not in BASELINES),  # sac has no N
        *(f"{ENV}__N{n}__td3_vs_sac.png" for n in SWEEP_NS),
    }
    assert {p.name for p in out.glob("*.png")} == figures
    for name in figures:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    assert not (out / "missing.txt").exists() and "incomplete" not in proc.stdout

    # rliable: with 2 seeds the IQM trims nothing, so it is the mean of the runs' scores (the mean
    # of their last 5 evaluations, here all 3), and the bootstrap interval lies within the scores
    rliable = out / "rliable"
    assert {p.name for p in rliable.glob("*.png")} == {
        f"{ENV}__iqm.png", *(f"{ENV}__N{n}__performance_profile.png" for n in SWEEP_NS),
        *(f"{ENV}__sac__N{n}__probability_of_improvement.png" for n in SWEEP_NS)}  # sac_qr over sac
    iqm_rows = read_csv_rows(rliable / "iqm.csv")
    assert [(r["algo"], r["n_quantiles"]) for r in iqm_rows] == [  # td3 before sac, the baseline first
        ("td3_qr", "7"), ("td3_qr", "51"), ("sac", "-"), ("sac_qr", "7"), ("sac_qr", "51")]
    for row in iqm_rows:
        scores = [np.mean(read_eval(tiny_sweep["dir"] / run_name(ENV, row["algo"], row["n_quantiles"], s) / "eval.csv")[1][-5:])
                  for s in SWEEP_SEEDS]
        assert float(row["iqm"]) == pytest.approx(np.mean(scores), rel=1e-4, abs=1e-4)
        assert min(scores) - 1e-3 <= float(row["ci_low"]) <= float(row["iqm"]) <= float(row["ci_high"]) <= max(scores) + 1e-3
    # only QR ran: no strategies to compare; sac_qr against the expected-value sac at each N
    poi = read_csv_rows(rliable / "probability_of_improvement.csv")
    assert [(r["base"], r["n_quantiles"], r["x"], r["y"]) for r in poi] == [("sac", str(n), "sac_qr", "sac") for n in SWEEP_NS]
    sac = [np.mean(read_eval(tiny_sweep["dir"] / run_name(ENV, "sac", None, s) / "eval.csv")[1][-5:]) for s in SWEEP_SEEDS]
    for row in poi:
        qr = [np.mean(read_eval(tiny_sweep["dir"] / run_name(ENV, "sac_qr", row["n_quantiles"], s) / "eval.csv")[1][-5:])
              for s in SWEEP_SEEDS]
        expected = np.mean([(x > y) + 0.5 * (x == y) for x in qr for y in sac])  # Mann-Whitney U / (m n)
        assert float(row["p_x_better"]) == pytest.approx(expected) and int(row["seeds_y"]) == len(SWEEP_SEEDS)
    assert "| sac_qr | sac (expected value) |" in (rliable / "probability_of_improvement.md").read_text()

    # the summary table, from the runs' own files: final and best return, wall time, over seeds
    rows = read_csv_rows(out / "summary.csv")
    assert [(r["algo"], r["n_quantiles"]) for r in rows] == [(r["algo"], r["n_quantiles"]) for r in iqm_rows]
    markdown = (out / "summary.md").read_text()
    for row in rows:
        run_dirs = [tiny_sweep["dir"] / run_name(ENV, row["algo"], row["n_quantiles"], s) for s in SWEEP_SEEDS]
        returns = [read_eval(d / "eval.csv")[1] for d in run_dirs]
        wall = [json.loads((d / "summary.json").read_text())["wall_time"] for d in run_dirs]
        final, best = [r[-1] for r in returns], [max(r) for r in returns]
        assert row["env"] == ENV and int(row["seeds"]) == len(SWEEP_SEEDS)
        for key, values in [("final_return", final), ("best_return", best), ("wall_time", wall)]:
            suffix = "_s" if key == "wall_time" else ""
            assert float(row[f"{key}_mean{suffix}"]) == pytest.approx(np.mean(values), rel=1e-4, abs=1e-4)
            assert float(row[f"{key}_std{suffix}"]) == pytest.approx(np.std(values), rel=1e-4, abs=1e-4)
        assert (f"| {row['algo']} | {row['n_quantiles']} | {len(SWEEP_SEEDS)} | "
                f"{np.mean(final):.1f} ± {np.std(final):.1f} | {np.mean(best):.1f} ± {np.std(best):.1f} |") in markdown

    # the per-run table: each seed's own first, final, score (mean of the last 5), best and its step
    rows = read_csv_rows(out / "runs.csv")
    assert len(rows) == len(SWEEP_RUNS)
    for row in rows:
        run_dir = tiny_sweep["dir"] / run_name(ENV, row["algo"], row["n_quantiles"], int(row["seed"]))
        steps, returns = read_eval(run_dir / "eval.csv")
        expected = {"first_return": returns[0], "final_return": returns[-1], "score": np.mean(returns[-5:]),
                    "best_return": max(returns), "best_step": steps[int(np.argmax(returns))],
                    "wall_time_s": json.loads((run_dir / "summary.json").read_text())["wall_time"]}
        for key, value in expected.items():
            assert float(row[key]) == pytest.approx(value, rel=1e-4, abs=1e-4), key
    assert f"| {rows[0]['algo']} | {rows[0]['n_quantiles']} | {rows[0]['seed']} |" in (out / "runs.md").read_text()
    assert "| sac | - | 1 |" in (out / "runs.md").read_text() and "| sac | - | 2 |" in (out / "summary.md").read_text()

    # the compute-time table: seconds per 1000 steps, and the ratio to QR (1 for the QR scripts)
    rows = read_csv_rows(out / "compute_time.csv")
    assert len(rows) == len(SWEEP_GROUPS)
    for row in rows:
        run_dirs = [tiny_sweep["dir"] / run_name(ENV, row["algo"], row["n_quantiles"], s) for s in SWEEP_SEEDS]
        summaries = [json.loads((d / "summary.json").read_text()) for d in run_dirs]
        per_1000 = [s["wall_time"] / s["steps"] * 1000 for s in summaries]
        assert float(row["s_per_1000_steps_mean"]) == pytest.approx(np.mean(per_1000), rel=1e-4)
        if row["algo"] in BASELINES:  # no N: no QR at its N to compare with
            assert row["n_quantiles"] == "-" and row["ratio_to_qr"] == "nan"
        else:
            assert float(row["ratio_to_qr"]) == pytest.approx(1.0)
    assert "| td3_qr |" in (out / "compute_time.md").read_text()
    assert "| algorithm | N = - | N = 7 | N = 51 |" in (out / "compute_time.md").read_text()


def test_plot_of_an_incomplete_sweep_says_what_is_missing(tiny_sweep, tmp_path):
    sweep = tmp_path / "sweep"
    shutil.copytree(tiny_sweep["dir"], sweep, ignore=shutil.ignore_patterns("*.pt", "events.*"))
    gone, unfinished = run_name(ENV, "sac_qr", 51, 2), run_name(ENV, "td3_qr", 7, 1)
    shutil.rmtree(sweep / gone)
    (sweep / unfinished / "summary.json").unlink()
    proc = benchmark("--plot", sweep)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "incomplete sweep: 2 run(s)" in proc.stdout
    missing = (sweep / "plots" / "missing.txt").read_text().splitlines()
    assert missing == [f"{unfinished}: unfinished, last evaluation at step {SWEEP_STEPS}", f"{gone}: not started"]
    seeds = {(r["algo"], r["n_quantiles"]): int(r["seeds"]) for r in read_csv_rows(sweep / "plots" / "summary.csv")}
    assert seeds[("td3_qr", "7")] == 1 and seeds[("sac_qr", "51")] == 1 and seeds[("sac_qr", "7")] == 2
    assert (sweep / "plots" / f"{ENV}__sac_qr__resolutions.png").exists()


def test_plot_without_finished_runs_is_an_error(tmp_path, assert_error_exit):
    assert "no finished run" in assert_error_exit(benchmark("--plot", tmp_path), code=2)


# ---------------------------------------------------------------------------------------------
# SLURM: a real single-node cluster on localhost
# ---------------------------------------------------------------------------------------------


def squeue(job_id, env) -> list:
    proc = subprocess.run(["squeue", "-h", "-j", job_id, "-o", "%i %T"], env=env, capture_output=True, text=True)
    return proc.stdout.split("\n")[:-1] if proc.returncode == 0 else []


def requeue_task_0_and_wait(job_id, env, deadline):
    """Requeue task 0 of the array, as a preemption would, and wait until the whole array has ended."""
    subprocess.run(["scontrol", "requeue", f"{job_id}_0"], env=env, check=True, capture_output=True)
    while squeue(job_id, env):
        assert time.time() < deadline, f"the array did not finish: {squeue(job_id, env)}"
        # a requeued task waits ~2 minutes before it may start again; let it start now
        subprocess.run(["scontrol", "update", f"JobId={job_id}_0", "StartTime=now"], env=env, capture_output=True)
        time.sleep(1)


def test_slurm_array_runs_the_sweep_and_requeued_tasks_resume(slurm, tmp_path):
    out, steps = tmp_path / "sweep", 400
    names = [run_name(ENV, "td3_qr", 7, s) for s in [1, 2]]
    sweep = ["--slurm", "--cpus-per-task", "1", "--algos", "td3_qr", "--n-quantiles", "7", "--seeds", "2",
             *TINY, "--total-timesteps", steps, "--output-dir", out, *TINY_SCRIPT_FLAGS]
    proc = benchmark(*sweep, env=slurm)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    job_id = proc.stdout.split("submitted job array ")[1].split(":")[0]

    # requeue task 0 once its run has a checkpoint, as a preemption would: it must resume from it
    deadline = time.time() + TIMEOUT_S
    while not (out / names[0] / "checkpoint.pt").exists():
        assert time.time() < deadline and not (out / names[0] / "summary.json").exists(), "task 0 never checkpointed"
        time.sleep(0.05)
    requeue_task_0_and_wait(job_id, slurm, deadline)

    for task, name in enumerate(names):
        assert_complete(out / name, steps=steps)
        task_log = (out / "slurm" / f"{job_id}_{task}.out").read_text()
        assert f"task {task}: {name}" in task_log and f"{name}: finished" in task_log
    log = (out / names[0] / "run.log").read_text()
    assert "stopped by the sweep (interrupted)" in log and "resume from checkpoint.pt" in log
    assert "DUE TO JOB REQUEUE" in (out / "slurm" / f"{job_id}_0.out").read_text()

    # submitting again: everything has finished, nothing is submitted
    again = benchmark(*sweep, env=slurm)
    assert again.returncode == 0 and "2 finished already, 0 to submit" in again.stdout, again.stdout + again.stderr


# ---------------------------------------------------------------------------------------------
# --plot's rliable aggregates on made-up scores with known answers
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def plot_module():
    """bench/plots/plot.py, the entry point: main, UserError."""
    return load_bench("plots.plot")


@pytest.fixture(scope="module")
def plot_runs(plot_module):
    """bench/plots/runs.py (reading the runs), the module bench/plots/plot.py imports."""
    return importlib.import_module("bench.plots.runs")


@pytest.fixture(scope="module")
def plot_stats(plot_module):
    """bench/plots/stats.py (the statistics, rliable's), the module bench/plots/plot.py imports."""
    return importlib.import_module("bench.plots.stats")


@pytest.fixture(scope="module")
def plot_figures(plot_module):
    """bench/plots/figures.py (matplotlib), the module bench/plots/plot.py imports."""
    return importlib.import_module("bench.plots.figures")


def fake_group(plot_runs, env, algo, n, finals, first=0.0, best=None):
    """RunResult per seed: evaluations first, best (seed 1) or final, then five that average to final."""
    runs = []
    for seed, final in enumerate(finals, start=1):
        peak = best if best is not None and seed == 1 else final
        returns = np.array([first, peak, final - 1.0, final + 1.0, final, final - 2.0, final + 2.0])
        runs.append(plot_runs.RunResult(env, algo, n, seed, Path("."), steps=np.arange(1, 8) * 1000,
                                        returns=returns, summary={}))
    return runs


def test_iqm_of_known_scores(plot_stats):
    scores = {("sac_qr", 7): np.array([[1.0], [2.0], [3.0], [4.0], [5.0], [6.0], [7.0], [100.0]])}
    point, low, high = plot_stats.iqm_estimates(scores, reps=200)[("sac_qr", 7)]
    assert point == pytest.approx(4.5)  # the middle half, 3 4 5 6: the outlier 100 is trimmed away
    assert low <= point <= high < 100


def test_iqm_interval_shrinks_with_more_seeds(plot_stats):
    # the same five scores, seen once, 4 and 20 times: the same IQM, known better each time
    scores, key, widths = np.array([80.0, 90.0, 100.0, 110.0, 120.0]), ("td3_qr", 7), []
    for copies in [1, 4, 20]:
        point, low, high = plot_stats.iqm_estimates({key: np.tile(scores, copies).reshape(-1, 1)}, reps=500)[key]
        assert point == pytest.approx(100.0) and low < 100.0 < high
        widths.append(high - low)
    assert widths[0] > widths[1] > widths[2]
    assert widths[2] < widths[0] / 3  # about 1/sqrt(20) of it


def test_a_dominating_strategy_has_probability_of_improvement_near_1(plot_stats):
    rng = np.random.default_rng(1)
    scores = {("td3_qr", 7): rng.normal(0.0, 1.0, (10, 1)), ("td3_iqn", 7): rng.normal(0.0, 1.0, (10, 1)),
              ("td3_fqf", 7): rng.normal(10.0, 1.0, (10, 1))}
    pairs = {name: xy for _, _, name, xy in plot_stats.strategy_pairs(scores)}
    assert set(pairs) == {"td3_qr,td3_iqn", "td3_qr,td3_fqf", "td3_iqn,td3_fqf"}
    estimates = plot_stats.improvement_estimates(pairs, reps=300)
    for name in ["td3_qr,td3_fqf", "td3_iqn,td3_fqf"]:  # X never beats the dominating fqf
        point, low, high = estimates[name]
        assert point == pytest.approx(0.0) and high < 0.05
    point, low, high = estimates["td3_qr,td3_iqn"]  # the same distribution: no evidence either way
    assert low < 0.5 < high


def test_intervals_are_seeded_entry_by_entry(plot_stats):
    # the same data, the same interval, whatever NumPy's global generator did before (rliable draws
    # from it: unseeded, every --plot gave other intervals), and whatever other entries are there
    # (adding a run folder of another algorithm or environment leaves this one's interval as it was)
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(5, 1)), rng.normal(size=(5, 1))
    alone = plot_stats.iqm_estimates({"a": a}, reps=200)
    np.random.rand(7)
    assert plot_stats.iqm_estimates({"a": a}, reps=200) == alone
    assert plot_stats.iqm_estimates({"b": b, "a": a}, reps=200)["a"] == alone["a"]
    pair = plot_stats.improvement_estimates({"a,b": (a, b)}, reps=200)
    assert plot_stats.improvement_estimates({"b,a": (b, a), "a,b": (a, b)}, reps=200)["a,b"] == pair["a,b"]


def test_profile_function_is_rliables(plot_stats):
    from rliable import library as rly

    scores, taus = np.random.default_rng(2).normal(0.0, 1.0, (7, 3)), np.linspace(-3, 3, 25)
    np.testing.assert_allclose(plot_stats.score_distribution(scores, taus), rly.score_distributions(scores, taus))


def test_scores_across_environments_are_min_max_normalised(plot_runs, plot_stats):
    groups = {}
    for env, scale in [("A-v0", 1.0), ("B-v0", 100.0)]:
        for algo, finals in [("td3_qr", [2.0, 4.0]), ("td3_fqf", [6.0, 8.0])]:
            groups[env, algo, 7] = fake_group(plot_runs, env, algo, 7, [scale * f for f in finals],
                                              first=scale * 0.0, best=scale * 10.0)
    matrices, normalisers = plot_stats.score_matrices(groups, last_evals=5)
    assert normalisers == {"A-v0": (0.0, 10.0), "B-v0": (0.0, 1000.0)}
    # scores: the mean of the last 5 evaluations, final - 1, + 1, 0, - 2, + 2, i.e. the final one
    np.testing.assert_allclose(matrices["A-v0"]["td3_fqf", 7], [[6.0], [8.0]])
    # B is A times 100: normalised, the two environments' columns agree
    np.testing.assert_allclose(matrices["all_envs"]["td3_qr", 7], [[0.2, 0.2], [0.4, 0.4]])


def test_seed_counts_read_as_english(plot_figures):
    """Figures say '1 seed', not '1 seeds'."""
    assert plot_figures.seeds_label(1) == "1 seed"
    assert plot_figures.seeds_label(3) == "3 seeds"


def write_fake_run(folder: Path, config: dict, returns):
    """A finished run folder: an evaluation every 100 steps."""
    write_run_folder(folder, config, returns, eval_every=100, summary={"wall_time": 10.0, "steps": 100 * len(returns)})


def test_plot_keeps_risk_and_noise_settings_apart(plot_module, plot_runs, tmp_path):
    # the same env, algorithm, N and seed, neutral and CVaR: two groups, never one
    base = {"env": "tasks.risky:RiskyChoice-v0", "algo": "sac_qr", "n_quantiles": 7, "seed": 1}
    write_fake_run(tmp_path / "a", {**base, "risk": "neutral", "risk_param": None}, [1.0, 1.5])
    write_fake_run(tmp_path / "b", {**base, "risk": "cvar", "risk_param": 0.25}, [1.0, 1.0])
    write_fake_run(tmp_path / "c", {**base, "seed": 2}, [1.0, 1.4])  # a config from before --risk: neutral
    write_fake_run(tmp_path / "d", {**base, "reward_noise": 1.0, "sticky_actions": 0.25, "obs_noise": 0.0}, [1.0, 1.2])
    runs = plot_runs.load_runs(tmp_path)
    assert sorted(run.task for run in runs) == ["tasks.risky:RiskyChoice-v0"] * 2 + [
        "tasks.risky:RiskyChoice-v0__cvar0.25", "tasks.risky:RiskyChoice-v0__rnoise1__sticky0.25"]
    # the setting is spelled as in the run folder's name (utils.naming: one spelling)
    from utils.naming import run_name

    assert run_name({**base, "risk": "cvar", "risk_param": 0.25}, "sac_qr", 0).endswith("__cvar0.25__0")
    assert plot_module.main([str(tmp_path), "--bootstrap-reps", "50"]) == 0
    summary = (tmp_path / "plots" / "summary.md").read_text()
    assert "## tasks.risky:RiskyChoice-v0__cvar0.25" in summary and "## tasks.risky:RiskyChoice-v0\n" in summary
    rows = list(csv.DictReader(open(tmp_path / "plots" / "summary.csv")))
    assert len(rows) == 3, rows


def test_plot_draws_calibration_when_the_runs_have_it(plot_module, plot_runs, tmp_path):
    base = {"env": "Pendulum-v1", "algo": "sac_qr", "n_quantiles": 7}
    for seed in (1, 2):
        write_fake_run(tmp_path / f"s{seed}", {**base, "seed": seed}, [-1000.0, -500.0, -200.0])
        rows = ["step,w1,mean_error,predicted_q,return_mean,return_std,episodes"]
        rows += [f"{(i + 1) * 100},{w1},{-w1 / 2},0,0,0,10" for i, w1 in enumerate([300.0, 100.0 * seed, 20.0 * seed])]
        (tmp_path / f"s{seed}" / "calibration.csv").write_text("\n".join(rows) + "\n")
    runs = plot_runs.load_runs(tmp_path)
    assert [run.calibration_w1.tolist() for run in runs] == [[300.0, 100.0, 20.0], [300.0, 200.0, 40.0]]
    assert plot_module.main([str(tmp_path), "--bootstrap-reps", "50"]) == 0
    assert (tmp_path / "plots" / "Pendulum-v1__calibration_w1.png").stat().st_size > 1000
    assert (tmp_path / "plots" / "Pendulum-v1__return_vs_calibration.png").stat().st_size > 1000
    # scores: the mean of the last 5 evaluations (all 3 here); seed 1 W1 140, seed 2 180
    row, = csv.DictReader(open(tmp_path / "plots" / "calibration.csv"))
    assert float(row["return_mean"]) == pytest.approx(-1700 / 3, rel=1e-5)
    assert float(row["w1_mean"]) == pytest.approx(160.0) and float(row["w1_std"]) == pytest.approx(20.0)
    assert float(row["mean_error_mean"]) == pytest.approx(-80.0)
    (tmp_path / "s1" / "calibration.csv").unlink()  # a group where a seed lacks it: no calibration figure
    for png in (tmp_path / "plots").glob("*calibration*.png"):
        png.unlink()
    assert plot_module.main([str(tmp_path), "--bootstrap-reps", "50"]) == 0
    assert not list((tmp_path / "plots").glob("*calibration*.png"))


def test_plot_across_environments_with_two_runs_of_one_seed(plot_module, tmp_path):
    # a seed run twice into one folder (two run folders, same env, algorithm, N, seed): the aggregate
    # across environments takes one run per seed and stays aligned by seed
    for folder, env, seed, returns in [("a", "Pendulum-v1", 1, [0.0, 1.0]), ("b", "Pendulum-v1", 1, [0.0, 2.0]),
                                       ("c", "Pendulum-v1", 2, [0.0, 3.0]), ("d", "MountainCarContinuous-v0", 1, [0.0, 4.0]),
                                       ("e", "MountainCarContinuous-v0", 2, [0.0, 5.0])]:
        write_fake_run(tmp_path / folder, {"env": env, "algo": "sac_qr", "n_quantiles": 7, "seed": seed}, returns)
    assert plot_module.main([str(tmp_path), "--bootstrap-reps", "50"]) == 0
    assert (tmp_path / "plots" / "rliable" / "all_envs__iqm.png").exists()


def test_plot_of_several_sweep_folders_draws_their_settings_together(plot_module, tmp_path):
    # one sweep folder per setting (the run names collide across them): drawn together, a settings figure
    base = {"env": "Pendulum-v1", "algo": "sac_iqn", "n_quantiles": 7}
    for sweep, extra, returns in [("uniform", {}, [-900.0, -300.0]), ("beta", {"tau_sampling": "beta:0.3,0.3"}, [-900.0, -600.0])]:
        for seed in (1, 2):
            run = tmp_path / sweep / f"Pendulum-v1__sac_iqn__N7__s{seed}"
            write_fake_run(run, {**base, **extra, "seed": seed}, returns)
            (run / "calibration.csv").write_text("step,w1,mean_error,predicted_q,return_mean,return_std,episodes\n"
                                                 "100,50,0,0,0,0,10\n200,20,0,0,0,0,10\n")
    out = tmp_path / "figs"
    assert plot_module.main([str(tmp_path / "uniform"), str(tmp_path / "beta"), "--out", str(out), "--bootstrap-reps", "50"]) == 0
    rows = {row["env"]: row for row in csv.DictReader(open(out / "summary.csv"))}
    assert sorted(rows) == ["Pendulum-v1", "Pendulum-v1__tau-beta0.3,0.3"]
    assert float(rows["Pendulum-v1__tau-beta0.3,0.3"]["final_return_mean"]) == -600.0
    assert (out / "Pendulum-v1__sac_iqn__N7__settings.png").stat().st_size > 1000
    # one folder alone has one setting: no settings figure
    assert plot_module.main([str(tmp_path / "beta"), "--bootstrap-reps", "50"]) == 0
    assert not list((tmp_path / "beta" / "plots").glob("*settings*"))


def test_plot_of_one_run_in_two_folders_is_an_error(plot_module, tmp_path):
    for sweep in ("a", "b"):
        write_fake_run(tmp_path / sweep / "Pendulum-v1__sac_qr__N7__s1",
                       {"env": "Pendulum-v1", "algo": "sac_qr", "n_quantiles": 7, "seed": 1}, [0.0, 1.0])
    with pytest.raises(plot_module.UserError, match="Pendulum-v1__sac_qr__N7__s1 .* is in two of the folders"):
        plot_module.main([str(tmp_path / "a"), str(tmp_path / "b")])


def test_spearman_rank_correlation(plot_stats):
    assert plot_stats.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert plot_stats.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks (0 1 2 3) against (0 2 1 3): 1 - 6 * 2 / (4 * 15) = 0.8
    assert plot_stats.spearman([0.1, 0.2, 0.3, 0.4], [5, 7, 6, 100]) == pytest.approx(0.8)


def test_probability_of_improvement_is_computed_per_n(plot_module, tmp_path):
    # the same pair at two N: at N = 7 fqf dominates qr, at N = 51 qr dominates fqf; each N its own
    # answer (one dict keyed by the pair's name alone once gave both rows the last N's)
    for n, qr, fqf in [(7, -500.0, -100.0), (51, -100.0, -500.0)]:
        for algo, level in [("sac_qr", qr), ("sac_fqf", fqf)]:
            for seed in (1, 2, 3):
                write_fake_run(tmp_path / f"{algo}_{n}_{seed}", {"env": "Pendulum-v1", "algo": algo, "n_quantiles": n,
                                                                  "seed": seed}, [-1000.0, level + seed])
    assert plot_module.main([str(tmp_path), "--bootstrap-reps", "50"]) == 0
    rows = {int(row["n_quantiles"]): float(row["p_x_better"])
            for row in csv.DictReader(open(tmp_path / "plots" / "rliable" / "probability_of_improvement.csv"))}
    assert rows == {7: 0.0, 51: 1.0}


def test_settings_of_one_environment_share_its_normaliser(plot_runs, plot_stats, tmp_path):
    # a forced-fraction setting where nothing learns must not score 1 on its own scale
    base = {"env": "Pendulum-v1", "algo": "sac_iqn", "n_quantiles": 7, "seed": 1}
    write_fake_run(tmp_path / "uniform", base, [-1000.0, -100.0])
    write_fake_run(tmp_path / "clustered", {**base, "tau_sampling": "clustered:3"}, [-1000.0, -900.0])
    groups = {(run.task, run.algo, run.n_quantiles): [run] for run in plot_runs.load_runs(tmp_path)}
    scores, normalisers = plot_stats.score_matrices(groups, last_evals=1)
    assert normalisers == {"Pendulum-v1": (-1000.0, -100.0), "Pendulum-v1__tau-clustered3": (-1000.0, -100.0)}
    assert plot_stats.ALL_ENVS not in scores  # one environment: its settings are not tasks to average over
    # with a second environment, one column each (in name order): (-50 + 100) / 100 for the other
    # environment, 1 for the default setting, (-900 + 1000) / 900 for the clustered one
    write_fake_run(tmp_path / "other", {**base, "env": "Other-v0"}, [-100.0, 0.0, -50.0])
    groups = {(run.task, run.algo, run.n_quantiles): [run] for run in plot_runs.load_runs(tmp_path)}
    scores, _ = plot_stats.score_matrices(groups, last_evals=1)
    assert scores[plot_stats.ALL_ENVS]["sac_iqn", 7] == pytest.approx(np.array([[0.5, 1.0, 100 / 900]]))


# ---------------------------------------------------------------------------------------------
# --plot with the expected-value baselines (no N) on made-up runs
# ---------------------------------------------------------------------------------------------


def write_baseline_sweep(root: Path, envs=("Pendulum-v1",), ns=(7, 51)):
    """Made-up finished runs, 3 seeds each: sac (expected value) scores about -300, sac_qr -100
    (better), sac_iqn -500 (worse), sac_fqf -300 + 10 (a hair above it); and td3 alone. config.json as
    the scripts write it: a baseline's has no n_quantiles."""
    for env in envs:
        for seed in (1, 2, 3):
            for algo, level in [("sac", -300.0), ("td3", -400.0)]:
                write_fake_run(root / run_name(env, algo, None, seed), {"env": env, "algo": algo, "seed": seed},
                               [-1000.0, level + seed])
            for n in ns:
                for algo, level in [("sac_qr", -100.0), ("sac_iqn", -500.0), ("sac_fqf", -290.0)]:
                    write_fake_run(root / run_name(env, algo, n, seed),
                                   {"env": env, "algo": algo, "n_quantiles": n, "seed": seed}, [-1000.0, level + seed])


def test_plot_draws_the_baseline_in_every_n_figure_of_its_base(plot_module, plot_figures, monkeypatch, tmp_path):
    write_baseline_sweep(tmp_path)
    legends, save = {}, plot_figures.save

    def recording_save(fig, path, written):  # the legend texts of each figure's axes
        legends[path.name] = [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
        save(fig, path, written)

    monkeypatch.setattr(plot_figures, "save", recording_save)
    assert plot_module.main([str(tmp_path), "--bootstrap-reps", "50"]) == 0
    for n in (7, 51):  # the expected-value sac beside the three strategies, in each N's figure
        assert legends[f"Pendulum-v1__sac__N{n}__fractions.png"] == [
            "sac (expected value) (3 seeds)", "fixed (QR) (3 seeds)", "sampled (IQN) (3 seeds)", "learned (FQF) (3 seeds)"]
        # TD3 against SAC: a panel of the expected-value agents, then the strategies (no td3_*: notes)
        assert legends[f"Pendulum-v1__N{n}__td3_vs_sac.png"][:2] == ["td3 (expected value) (3 seeds)",
                                                                      "sac (expected value) (3 seeds)"]
        assert "sac (expected value) (3 seeds)" in legends[f"Pendulum-v1__N{n}__performance_profile.png"]
    # td3 has no distributional sibling here: no fractions figure of its own; no resolutions of a baseline
    assert not [name for name in legends if "td3__N" in name or "__td3__resolutions" in name or "__sac__resolutions" in name]

    # P(X > Y) of each distributional agent over sac, per N: qr always above, iqn never, fqf always
    rliable = tmp_path / "plots" / "rliable"
    rows = read_csv_rows(rliable / "probability_of_improvement.csv")
    over_sac = {(r["x"], int(r["n_quantiles"])): float(r["p_x_better"]) for r in rows if r["y"] == "sac"}
    assert over_sac == {(x, n): p for n in (7, 51) for x, p in [("sac_qr", 1.0), ("sac_iqn", 0.0), ("sac_fqf", 1.0)]}
    assert all(r["base"] == "sac" for r in rows) and len(rows) == 2 * (3 + 3)  # and the strategies pairwise
    assert "| Pendulum-v1 | SAC | 7 | sac_iqn | sac (expected value) | 3 / 3 | 0.00 [0.00, 0.00] |" in (
        rliable / "probability_of_improvement.md").read_text()
    assert {f"Pendulum-v1__sac__N{n}__probability_of_improvement.png" for n in (7, 51)} <= {p.name for p in rliable.glob("*.png")}

    # the tables: the baselines with N "-", before their base's strategies
    plots = tmp_path / "plots"
    summary = [(r["algo"], r["n_quantiles"]) for r in read_csv_rows(plots / "summary.csv")]
    assert summary == [("td3", "-"), ("sac", "-"), ("sac_qr", "7"), ("sac_qr", "51"), ("sac_iqn", "7"),
                       ("sac_iqn", "51"), ("sac_fqf", "7"), ("sac_fqf", "51")]
    assert "| sac | - | 3 | -298.0 ± 0.8 |" in (plots / "summary.md").read_text()
    runs = [r for r in read_csv_rows(plots / "runs.csv") if r["algo"] == "sac"]
    assert [(r["n_quantiles"], r["seed"]) for r in runs] == [("-", "1"), ("-", "2"), ("-", "3")]
    assert "| sac | - | 2 | -1000.0 | -298.0 |" in (plots / "runs.md").read_text()
    assert [(r["algo"], r["n_quantiles"]) for r in read_csv_rows(rliable / "iqm.csv")] == summary
    assert "| td3 | 50.00 ± 0.00 | – | – |" in (plots / "compute_time.md").read_text()
    assert not (plots / "missing.txt").exists()


def test_plot_of_baselines_alone(plot_module, tmp_path):
    # a sweep of td3 and sac only, two environments: no N anywhere, nothing that groups by N breaks
    for env in ("Pendulum-v1", "Other-v0"):
        for seed in (1, 2):
            for algo, level in [("td3", -200.0), ("sac", -100.0)]:
                write_fake_run(tmp_path / run_name(env, algo, None, seed), {"env": env, "algo": algo, "seed": seed},
                               [-1000.0, level * seed])
                rows = ["step,w1,mean_error,predicted_q,return_mean,return_std,episodes", "100,50,0,0,0,0,10", "200,20,0,0,0,0,10"]
                (tmp_path / run_name(env, algo, None, seed) / "calibration.csv").write_text("\n".join(rows) + "\n")
    assert plot_module.main([str(tmp_path), "--bootstrap-reps", "50"]) == 0
    plots = tmp_path / "plots"
    assert {p.name for p in plots.glob("*.png")} == {
        f"{env}__{name}.png" for env in ("Pendulum-v1", "Other-v0")
        for name in ("td3_vs_sac", "calibration_w1", "return_vs_calibration")}
    assert {p.name for p in (plots / "rliable").glob("*.png")} == {
        f"{env}__{name}.png" for env in ("Pendulum-v1", "Other-v0", "all_envs") for name in ("iqm", "performance_profile")}
    assert not (plots / "rliable" / "probability_of_improvement.csv").exists()  # nothing distributional to compare
    iqm = read_csv_rows(plots / "rliable" / "iqm.csv")
    assert [(r["env"], r["algo"], r["n_quantiles"], r["tasks"]) for r in iqm if r["env"] == "all_envs"] == [
        ("all_envs", "td3", "-", "2"), ("all_envs", "sac", "-", "2")]
    assert {r["n_quantiles"] for r in read_csv_rows(plots / "calibration.csv")} == {"-"}


def test_missing_runs_count_a_baseline_once_per_env_and_seed(plot_module, plot_runs, tmp_path):
    # without sweep.json the runs asked for are every combination of what is there, a baseline's
    # without N; a folder without config.json is read from its name
    env = "tasks.risky:RiskyChoice-v0"
    folder = env.replace(":", "_")
    for algo, n, seed in [("sac_qr", 7, 1), ("sac_qr", 51, 1), ("sac_qr", 7, 2), ("sac_qr", 51, 2), ("sac", None, 1)]:
        config = {"env": env, "algo": algo, "seed": seed, **({} if n is None else {"n_quantiles": n})}
        write_fake_run(tmp_path / run_name(folder, algo, n, seed), config, [0.0, 1.0])
    (tmp_path / run_name(folder, "sac", None, 3)).mkdir()  # started, nothing written yet: its name says what it is
    runs = plot_runs.load_runs(tmp_path)
    assert sorted((r.algo, r.n_quantiles, r.seed) for r in runs if r.algo == "sac") == [("sac", None, 1), ("sac", None, 3)]
    assert plot_module.main([str(tmp_path), "--bootstrap-reps", "50"]) == 0
    assert (tmp_path / "plots" / "missing.txt").read_text().splitlines() == [
        f"{run_name(folder, 'sac', None, 2)}: not started", f"{run_name(folder, 'sac', None, 3)}: unfinished",
        f"{run_name(folder, 'sac_qr', 7, 3)}: not started", f"{run_name(folder, 'sac_qr', 51, 3)}: not started"]


def test_a_sweep_may_continue_with_other_calibration_flags_only(sweep_module, tmp_path):
    def record(*extra, steps=100):
        settings = sweep_module.Settings(str(tmp_path), steps, 50, 1, list(extra), sys.executable, "algos")
        sweep_module.record_sweep(settings, [sweep_module.Run(ENV, "td3_qr", 7, 1)])
        return json.loads((tmp_path / "sweep.json").read_text())["settings"]["extra_args"]

    assert record("--checkpoint-freq", "50") == ["--checkpoint-freq", "50"]
    later = ["--calibration-freq", "1000", "--checkpoint-freq", "50", "--calibration-episodes=3"]
    assert record(*later, steps=200) == later  # the latest kept
    for other in (["--checkpoint-freq", "60"], ["--checkpoint-freq", "50", "--gamma", "0.9"],
                  ["--calibration-freq", "1000"]):
        with pytest.raises(sweep_module.UserError, match="other settings"):
            record(*other, steps=200)
    assert sweep_module.without_measurement_flags(later) == ["--checkpoint-freq", "50"]


def test_a_sweep_continues_to_a_larger_total(tmp_path, assert_error_exit):
    """The same command with a larger --total-timesteps continues every finished run of the folder from its
    last checkpoint (issue 38); a smaller one is refused in one line, and leaves the runs as they were."""
    args = ["--algos", "td3_qr", "--n-quantiles", "7", "--seeds", "1", *TINY, "--output-dir", tmp_path, "--jobs", "1"]
    name = run_name(ENV, "td3_qr", 7, 1)
    first = benchmark(*args, "--total-timesteps", "100", *TINY_SCRIPT_FLAGS)
    assert first.returncode == 0, first.stdout + first.stderr
    assert json.loads((tmp_path / name / "summary.json").read_text())["steps"] == 100
    longer = benchmark(*args, "--total-timesteps", "200", *TINY_SCRIPT_FLAGS)
    assert longer.returncode == 0, longer.stdout + longer.stderr
    assert "0 finished already, 1 to run" in longer.stdout
    assert json.loads((tmp_path / name / "summary.json").read_text())["steps"] == 200
    steps = [int(line.split(",")[0]) for line in (tmp_path / name / "eval.csv").read_text().splitlines()[1:]]
    assert steps == [100, 200]
    assert json.loads((tmp_path / "sweep.json").read_text())["settings"]["total_timesteps"] == 200
    fewer = benchmark(*args, "--total-timesteps", "150", *TINY_SCRIPT_FLAGS)
    assert "is fewer (a larger one continues it)" in assert_error_exit(fewer, 2)
    assert json.loads((tmp_path / name / "summary.json").read_text())["steps"] == 200
