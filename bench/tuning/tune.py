"""Hyperparameter studies as the paper tuned (shared/paper.tex, "Hyperparameter Tuning"): one optuna
study per (environment, algorithm, N), each trial a real run of the algorithm's script, optuna's
median pruner, on this machine or as a SLURM job array of workers.

    ./benchmark.sh --tune [flags] [-- flags for every trial's script]     (benchmark.sh calls this)
    ./benchmark.sh --tune                                                  the paper's protocol: 18 studies
    ./benchmark.sh --tune --report [the same flags]                        only the tables and figures

The protocol (defaults the paper's): a study for each of the six distributional scripts at N = 7, 51
and 100 on HumanoidBulletEnv-v0; --trials 105 hyperparameter sets per study, each trained for up
to --total-timesteps 500000 steps, evaluated every --eval-freq steps; optuna's median pruner, which
may stop a trial from a third of its steps on, once 5 trials have completed; optuna's TPE sampler,
seeded. The search space is what the paper adapted, the learning rate (and FQF's fraction-proposal
learning rate), log-uniform; --search-space FILE widens it.

How a trial runs (the same locally and on SLURM):
- a trial is the script run with the trial's parameters, --seed 1 and --resume, into its own folder
  OUTPUT_DIR/<study>/trial_<number>/ (the script's config.json, eval.csv, checkpoint.pt, ...; its
  output in run.log); the worker reads eval.csv as it grows and reports each evaluation's score;
- the score: the mean of the last 5 evaluation returns, as the sweep's rliable figures score a run
  (bench/plots/runs.final_score); at each evaluation the mean of the last 5 so far, so that the pruner
  compares trials at the same step;
- a pruned trial's process is stopped and its folder gets pruned.json; a failed one's failed.json;
- an interrupted trial (Ctrl-C, scancel, a SLURM requeue or preemption) is failed and queued again
  with the same parameters and folder: it resumes from its checkpoint; a killed worker's trial (no
  heartbeat for --stale-after seconds, 300) likewise, by the next worker that looks; if that
  worker's script still runs, the retry waits for it to end, and takes its result if it finished;
- running the same command again continues every study: finished and pruned trials are kept,
  queued ones run first, and it stops when each study has --trials finished or pruned trials;
- --jobs K workers on a machine with several GPUs: worker i runs its trials on GPU i mod their number
  (sweep.gpu_slots finds them, as for the sweep's runs).
"""

import argparse
import ast
import contextlib
import csv
import fcntl
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, str(ROOT))
from bench.sweep import sweep  # noqa: E402
from bench.sweep.sweep import (INTERRUPTED, REPO_ROOT, Attempt, Run, Settings, StopSignal, UserError, lock_run,  # noqa: E402
                               plural)
from bench.errors import exit_with  # noqa: E402
from bench.tuning import report  # noqa: E402
from bench.tuning.study import (SCORE_EVALS, TRIAL_SEED, folder_of, load, open_storage, quiet_optuna)  # noqa: E402

# The paper's protocol: every base algorithm x fraction strategy x N, on Humanoid alone
PAPER_ALGOS = [algo for algo in sweep.ALGOS if algo not in sweep.EXPECTED_VALUE]
PAPER_ENV = "HumanoidBulletEnv-v0"
TRIALS = 105  # the paper's budget: 105 hyperparameter sets per variant
TOTAL_TIMESTEPS = 500_000  # each set trained for up to 5e5 steps
HEARTBEAT_S = 30  # a running trial's worker writes its time this often (or 4 times per STALE_S) ...
STALE_S = 300  # ... and a trial whose heartbeat is older than this lost its worker: retried
POLL_S = 0.2  # how often a worker reads its trial's eval.csv (a small file: cheap)
FAILURES_IN_A_ROW = 3  # a worker whose trials fail this often in a row stops: something is broken

LEARNING_RATE = {"distribution": "log_uniform", "low": 1e-5, "high": 1e-2}  # 3 decades around 2e-4..1e-3
FPN_LEARNING_RATE = {"distribution": "log_uniform", "low": 1e-7, "high": 1e-4}  # around 2e-6..5e-6
DISTRIBUTIONS = {"log_uniform", "uniform", "int", "categorical"}
# What the tuner sets for every trial itself: not tunable, and not to be given after --
CONTROLLED = {"env", "seed", "total_timesteps", "eval_freq", "eval_episodes", "output_dir", "run_name",
              "resume", "threads", "progress", "n_quantiles"}


def default_space(algo: str) -> dict:
    """What the paper adapted: the learning rate, and FQF's fraction-proposal learning rate."""
    space = {"learning_rate": dict(LEARNING_RATE)}
    if algo.endswith("_fqf"):
        space["fpn_learning_rate"] = dict(FPN_LEARNING_RATE)
    return space


def script_defaults(script: Path) -> dict:
    """The flags of a script and their defaults: the fields of its Args and of utils.run.RunArgs, read
    from the source (importing the script would import torch; a default that is not a literal is None)."""
    fields = {}
    for path, cls in [(script.parent / "utils" / "run.py", "RunArgs"), (script, "Args")]:
        if not path.exists():
            continue
        tree = ast.parse(path.read_text())
        for node in tree.body:
            if isinstance(node, ast.ClassDef) and node.name == cls:
                for item in node.body:
                    if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
                        try:
                            fields[item.target.id] = ast.literal_eval(item.value) if item.value else None
                        except ValueError:
                            fields[item.target.id] = None
    return fields


# ---------------------------------------------------------------------------------------------
# The search space
# ---------------------------------------------------------------------------------------------


def read_space_file(path: str) -> dict:
    """A search space file: a mapping from a parameter (a script flag, learning_rate or
    --learning-rate) to {distribution: log_uniform | uniform | int | categorical, low, high} (int:
    also log: true; categorical: choices: [...]), in JSON or YAML."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise UserError(f"cannot read the search space {path}: {e.strerror}")
    try:
        import yaml  # optuna's own dependency; JSON is YAML too
        space = yaml.safe_load(text)
    except Exception as e:
        raise UserError(f"{path} is neither JSON nor YAML: {str(e).splitlines()[0]}")
    if not isinstance(space, dict) or not space:
        raise UserError(f"{path} must map each parameter to its distribution, e.g. "
                        "learning_rate: {distribution: log_uniform, low: 1e-5, high: 1e-2}")
    for spec in space.values():
        for key in ["low", "high"]:  # YAML reads 1e-5 (no dot) as a string
            if isinstance(spec, dict) and isinstance(spec.get(key), str):
                try:
                    spec[key] = float(spec[key])
                except ValueError:
                    pass
    return {str(name).lstrip("-").replace("-", "_"): spec for name, spec in space.items()}


def check_space(space: dict, algo: str, flags: dict, source: str):
    """Refuse what no trial could run: an unknown or controlled parameter, an impossible range."""
    for name, spec in space.items():
        where = f"{source}: {name}"
        if name in CONTROLLED:
            raise UserError(f"{where}: the tuner sets --{name.replace('_', '-')} itself; it cannot be tuned")
        if name not in flags:
            raise UserError(f"{where}: {algo} has no flag --{name.replace('_', '-')}")
        if not isinstance(spec, dict) or spec.get("distribution") not in DISTRIBUTIONS:
            raise UserError(f"{where}: needs a distribution, one of {', '.join(sorted(DISTRIBUTIONS))}")
        kind = spec["distribution"]
        if kind == "categorical":
            if not isinstance(spec.get("choices"), list) or not spec["choices"]:
                raise UserError(f"{where}: a categorical parameter needs a non-empty list of choices")
            continue
        low, high = spec.get("low"), spec.get("high")
        numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (low, high))
        if not numbers:
            raise UserError(f"{where}: low and high must be finite numbers, got {low!r} and {high!r}")
        if kind == "int" and not (float(low).is_integer() and float(high).is_integer()):
            raise UserError(f"{where}: an int parameter needs whole low and high, got {low} and {high}")
        if low >= high:
            raise UserError(f"{where}: low {low} must be below high {high}")
        if (kind == "log_uniform" or spec.get("log")) and low <= 0:
            raise UserError(f"{where}: a log scale needs low above 0, got {low}")


def suggest(trial, space: dict) -> dict:
    """The trial's parameters, drawn from the space (or the queued ones of a retried trial)."""
    params = {}
    for name, spec in space.items():
        kind = spec["distribution"]
        if kind == "categorical":
            params[name] = trial.suggest_categorical(name, spec["choices"])
        elif kind == "int":
            params[name] = trial.suggest_int(name, int(spec["low"]), int(spec["high"]), log=bool(spec.get("log")))
        else:
            params[name] = trial.suggest_float(name, float(spec["low"]), float(spec["high"]),
                                               log=kind == "log_uniform")
    return params


def flag_words(params: dict) -> list:
    """--learning-rate 0.00041 ... for the script (a bool as --flag / --no-flag, as tyro spells it)."""
    words = []
    for name, value in params.items():
        flag = name.replace("_", "-")
        if isinstance(value, bool):
            words.append(f"--{flag}" if value else f"--no-{flag}")
        else:
            words += [f"--{flag}", repr(value) if isinstance(value, float) else str(value)]
    return words


# ---------------------------------------------------------------------------------------------
# Studies and their storage
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Trial(Run):
    """One trial's run: a Run of the sweep whose folder is the trial's."""

    folder: str

    @property
    def name(self) -> str:
        return self.folder


def study_name(env: str, algo: str, n) -> str:
    """<env>__<algo>__N<n> (a baseline: <env>__<algo>): the sweep's run name without its seed."""
    return Run(env, algo, n, TRIAL_SEED).name.rsplit("__s", 1)[0]


def protocol(config: dict, spec: dict) -> dict:
    """What must not change within one study (--trials may: a study can be extended)."""
    return {key: config[key] for key in ["total_timesteps", "eval_freq", "eval_episodes", "extra_args"]} | \
        {"space": spec["space"]}


def prepare_studies(config: dict, create: bool = True):
    """Open the storage and check every existing study's protocol first, then create the missing
    studies (unless not `create`): a refused command leaves every study as it was."""
    import optuna
    try:
        storage = open_storage(config["storage"])
        existing = {s.study_name: s for s in optuna.get_all_study_summaries(storage, include_best_trial=False)}
    except Exception as e:  # a missing driver, an unreachable server, a folder that is not there
        raise UserError(f"cannot open the storage {config['storage']}: {str(e).strip().splitlines()[0]}")
    for spec in config["studies"]:
        if spec["name"] in existing:
            old = existing[spec["name"]].user_attrs.get("protocol")
            if old != protocol(config, spec):
                raise UserError(f"study {spec['name']} in {config['storage']} was run with {old}, not "
                                f"{protocol(config, spec)}: use another --output-dir or --storage")
    for spec in config["studies"] if create else []:
        if spec["name"] not in existing:
            study = optuna.create_study(study_name=spec["name"], storage=storage, direction="maximize")
            study.set_user_attr("protocol", protocol(config, spec))
            study.set_user_attr("study", {k: spec[k] for k in ["env", "algo", "n_quantiles"]})


# ---------------------------------------------------------------------------------------------
# A worker: trials until every study has its budget
# ---------------------------------------------------------------------------------------------


class Interrupted(Exception):
    """The worker was asked to stop; its trial is queued again."""


def requeue(study, trial, why: str):
    """Queue a failed trial again with its parameters and folder: it resumes from its checkpoint."""
    study.enqueue_trial(trial.params, user_attrs={"folder": trial.user_attrs.get("folder", folder_of(trial)),
                                                  "retry_of": trial.number, "why": why})


def retry_stale(study, stale_s: float = STALE_S):
    """Fail and queue again every running trial whose worker stopped beating for `stale_s` seconds
    (killed, node lost); only the worker that manages to fail it queues it."""
    from optuna.trial import TrialState
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        beat = trial.user_attrs.get("heartbeat") or trial.datetime_start.timestamp()
        if time.time() - beat > stale_s:
            try:
                study._storage.set_trial_state_values(trial._trial_id, TrialState.FAIL)
            except Exception:
                continue  # another worker got there first, or it just finished
            requeue(study, trial, "its worker stopped")
            print(f"{study.study_name} trial {trial.number}: no heartbeat for {stale_s:g} s, queued again", flush=True)


def budget_left(study, trials: int) -> bool:
    """Whether to ask for another trial: a queued one waits, or finished + running trials are short."""
    from optuna.trial import TrialState
    states = [t.state for t in study.get_trials(deepcopy=False)]
    done = sum(s in (TrialState.COMPLETE, TrialState.PRUNED) for s in states)
    return TrialState.WAITING in states or done + states.count(TrialState.RUNNING) < trials


def over_budget(study, trial, trials: int) -> bool:
    """A new trial asked for while another worker took the last queued one (between budget_left and
    ask): one too many. It is told FAIL, never run, with a note, and the worker stops asking."""
    from optuna.trial import TrialState
    if "retry_of" in trial.user_attrs:  # a queued trial: always run
        return False
    states = [t.state for t in study.get_trials(deepcopy=False)]
    if sum(s in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING) for s in states) <= trials:
        return False
    trial.set_user_attr("why", "not run: another worker took the study's last trial meanwhile")
    study.tell(trial, state=TrialState.FAIL)
    return True


def read_returns(path: Path) -> list:
    """(step, mean_return) of every evaluation written so far."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError:
        return []
    out = []
    for row in rows:
        try:
            out.append((int(row["step"]), float(row["mean_return"])))
        except (KeyError, TypeError, ValueError):
            break  # a row being written
    return out


def score(returns: list) -> float:
    """The mean of the last SCORE_EVALS evaluation returns (fewer, early on)."""
    values = [r for _, r in returns[-SCORE_EVALS:]]
    return sum(values) / len(values)


def run_trial(config: dict, spec: dict, study, trial, threads: int, stop: StopSignal) -> str:
    """Run one trial to its end; tells the study. Returns 'complete', 'pruned' or 'failed'."""
    from optuna.trial import TrialState
    params = suggest(trial, spec["space"])
    folder = folder_of(trial)
    trial.set_user_attr("folder", folder)
    trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
    trial.set_user_attr("heartbeat", time.time())
    settings = Settings(output_dir=str(Path(config["output_dir"]) / spec["name"]),
                        total_timesteps=config["total_timesteps"], eval_freq=config["eval_freq"],
                        eval_episodes=config["eval_episodes"], extra_args=config["extra_args"] + flag_words(params),
                        python=config["python"], algos_dir=config["algos_dir"])
    run = Trial(spec["env"], spec["algo"], spec["n_quantiles"], TRIAL_SEED, folder)
    run_dir = settings.run_dir(run)
    label = f"{spec['name']} trial {trial.number} ({' '.join(f'{k}={v:.3g}' if isinstance(v, float) else f'{k}={v}' for k, v in params.items())})"
    lock_fd = lock_run(run_dir)
    while lock_fd is None:  # the script of a killed worker still runs in it: wait until it ends
        if stop.name:
            interrupted(study, trial, time.time(), [], stop.name)
        time.sleep(2)
        trial.set_user_attr("heartbeat", time.time())
        lock_fd = lock_run(run_dir)
    if (run_dir / "summary.json").exists():  # that script finished the run: nothing to redo
        os.close(lock_fd)
        return finished(study, trial, time.time(), read_returns(run_dir / "eval.csv"), label)
    (run_dir / "pruned.json").unlink(missing_ok=True)
    attempt = Attempt(run, settings, threads, lock_fd)
    print(f"{label}: {'resumed' if 'retry_of' in trial.user_attrs else 'started'} in {run_dir}", flush=True)
    reported, beat = set(), time.time()
    while True:
        ended = attempt.proc.poll() is not None
        returns = read_returns(run_dir / "eval.csv")
        for i, (step, _) in enumerate(returns):
            if step in reported:
                continue
            reported.add(step)
            trial.report(score(returns[:i + 1]), step)
            if not ended and attempt.proc.poll() is None and trial.should_prune():
                attempt.stop()
                if (run_dir / "summary.json").exists():  # it finished meanwhile: a complete trial
                    return finished(study, trial, attempt.start, read_returns(run_dir / "eval.csv"), label)
                with open(run_dir / "pruned.json", "w") as f:
                    json.dump({"step": step, "score": score(returns[:i + 1]), "trial": trial.number,
                               "time": time.strftime("%Y-%m-%d %H:%M:%S")}, f, indent=1)
                with open(run_dir / "run.log", "a") as f:
                    f.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} pruned by the tuner at step {step}\n")
                trial.set_user_attr("steps", step)
                trial.set_user_attr("wall_s", time.time() - attempt.start)
                study.tell(trial, state=TrialState.PRUNED)
                print(f"{label}: pruned at step {step}, score so far {score(returns[:i + 1]):.1f}", flush=True)
                return "pruned"
        if ended:
            break
        if stop.name:
            attempt.stop()
            if (run_dir / "summary.json").exists():  # it had finished: keep it
                finished(study, trial, attempt.start, read_returns(run_dir / "eval.csv"), label)
                raise Interrupted(stop.name)
            interrupted(study, trial, attempt.start, returns, stop.name)
        if time.time() - beat > min(HEARTBEAT_S, config["stale_after"] / 4):
            trial.set_user_attr("heartbeat", beat := time.time())
        time.sleep(POLL_S)
    state = attempt.finish(attempt.proc.returncode)
    returns = read_returns(run_dir / "eval.csv")
    trial.set_user_attr("steps", returns[-1][0] if returns else 0)
    trial.set_user_attr("wall_s", time.time() - attempt.start)
    if state == "interrupted":  # Ctrl-C reached the script itself
        interrupted(study, trial, attempt.start, returns, "an interruption of its script")
    if state == "finished" and returns and math.isfinite(score(returns)):
        return finished(study, trial, attempt.start, returns, label)
    why = attempt.why_failed() if state == "failed" else "no finite score"
    trial.set_user_attr("note", why)
    study.tell(trial, state=TrialState.FAIL)
    print(f"{label}: FAILED ({why}); log: {run_dir / 'run.log'}", flush=True)
    if state == "failed" and why.startswith("exit 2"):
        raise UserError(f"{spec['algo']} refused its flags ({why}); see {run_dir / 'run.log'}")
    return "failed"


def finished(study, trial, start: float, returns, label: str) -> str:
    """The trial's run has finished (its script started at time `start`): its score to the study."""
    trial.set_user_attr("steps", returns[-1][0])
    trial.set_user_attr("wall_s", time.time() - start)
    study.tell(trial, score(returns))
    print(f"{label}: complete, score {score(returns):.1f} at step {returns[-1][0]} "
          f"({time.time() - start:.0f} s)", flush=True)
    return "complete"


def interrupted(study, trial, start: float, returns, why: str):
    """The trial stops unfinished: failed, and queued again to resume from its checkpoint."""
    from optuna.trial import TrialState
    trial.set_user_attr("steps", returns[-1][0] if returns else 0)
    trial.set_user_attr("wall_s", time.time() - start)
    trial.set_user_attr("note", f"interrupted ({why}); queued again")
    study.tell(trial, state=TrialState.FAIL)
    requeue(study, trial, "interrupted")
    raise Interrupted(why)


@contextlib.contextmanager
def claiming(config: dict):
    """Held while a worker picks its next trial. Under SQLite two workers could pop the same queued
    trial (SQLite ignores the row lock optuna asks for) and both run it, the second failing on the
    finished trial: an exclusive lock on the storage's file beside it (<file>.claim.lock) makes the
    pick one worker at a time. Journal and server storages pick atomically themselves."""
    path = config["storage"].removeprefix("sqlite:///") if config["storage"].startswith("sqlite:///") else None
    if path is None:
        yield
        return
    fd = os.open(path + ".claim.lock", os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            pass  # a file system without flock: as before, unlocked
        yield
    finally:
        os.close(fd)  # releases the lock


def work(config: dict, worker: int, threads: int) -> int:
    """Trials, study after study, until each has its budget or this worker is stopped."""
    quiet_optuna()
    stop = StopSignal()
    for spec in config["studies"]:
        study = load(config, spec, worker)
        failures = 0
        while not stop.name:
            with claiming(config):
                retry_stale(study, config["stale_after"])
                if not budget_left(study, config["trials"]):
                    break
                trial = study.ask()
                if over_budget(study, trial, config["trials"]):
                    break
            try:
                outcome = run_trial(config, spec, study, trial, threads, stop)
            except Interrupted as e:
                print(f"worker {worker}: stopped ({e}); {spec['name']} trial {trial.number} is queued to resume",
                      flush=True)
                return 130
            failures = failures + 1 if outcome == "failed" else 0
            if failures >= FAILURES_IN_A_ROW:
                print(f"worker {worker}: {failures} trials failed in a row, stopping; see their run.log", flush=True)
                return 1
    return 130 if stop.name else 0


# ---------------------------------------------------------------------------------------------
# On this machine: K workers; on SLURM: a job array of workers
# ---------------------------------------------------------------------------------------------


def run_local(config: dict, config_path: Path, jobs: int, threads: int) -> int:
    print(f"{plural(len(config['studies']), 'study')}, {config['trials']} trials each, {jobs} worker(s) with "
          f"{threads} torch thread(s) each; storage {config['storage']}", flush=True)
    if jobs == 1:
        return work(config, 0, threads)
    gpus = sweep.gpu_slots(config["extra_args"])  # several GPUs: worker i on GPU i mod their number
    if gpus:
        print(f"spread over {len(gpus)} GPUs: worker i gets CUDA_VISIBLE_DEVICES={gpus[0]}, {gpus[1]}, ...", flush=True)
    workers = [subprocess.Popen([sys.executable, __file__, "--worker", str(config_path), "--worker-index", str(i),
                                 "--threads", str(threads)],
                                env={**os.environ, "CUDA_VISIBLE_DEVICES": gpus[i % len(gpus)]} if gpus else None)
               for i in range(jobs)]
    stop = StopSignal()
    while any(w.poll() is None for w in workers) and not stop.name:
        time.sleep(0.2)
    if stop.name:  # Ctrl-C from a terminal reached them too; a kill of this process alone did not
        for w in workers:
            if w.poll() is None:
                w.send_signal(signal.SIGINT)  # each stops its trial, which is queued to resume
    codes = [w.wait() for w in workers]
    return 130 if any(c in INTERRUPTED or c == 130 for c in codes) else max(codes)


def submit_slurm(args, config: dict, config_path: Path) -> int:
    if config["storage"].startswith("sqlite"):
        print("warning: an SQLite file on a shared file system is unreliable with many workers; "
              "prefer --storage journal:FILE or a PostgreSQL URL", file=sys.stderr)
    cmd = sweep.sbatch_array(args, config["output_dir"], args.jobs or 1,
                             [config["python"], str(Path(__file__).resolve()), "--worker", str(config_path)])
    (Path(config["output_dir"]) / "slurm").mkdir(parents=True, exist_ok=True)
    job_id = sweep.submit(cmd)
    print(f"submitted job array {job_id}: {args.jobs or 1} worker(s), pulling trials from {config['storage']}\n"
          f"  watch it:  squeue -j {job_id}    worker logs: {config['output_dir']}/slurm/{job_id}_<task>.out\n"
          f"  when it is done:  the same command with --report (tables and figures)\n"
          f"  to add workers, or continue after a time limit: submit the same command again")
    return 0


def parse_args(argv):
    """The tuner's flags; everything after a lone `--` goes to every trial's script unchanged."""
    argv, extra = sweep.split_extra(argv)
    p = argparse.ArgumentParser(
        prog="benchmark.sh --tune", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Optuna studies, one per (environment, algorithm, N), as the paper tuned: --trials sets each "
                    "trained up to --total-timesteps steps, the median pruner from a third of them. Trials are "
                    "runs of the scripts; the same command, run again, continues every study.",
        epilog="flags after a lone -- go to every trial's script, e.g.  benchmark.sh --tune -- --hidden-dim 64\n"
               "optuna-dashboard (pip install optuna-dashboard) opens the same storage in a browser:\n"
               "  optuna-dashboard sqlite:///runs/tune/tune.db")
    p.add_argument("--algos", default=" ".join(PAPER_ALGOS),
                   help="algorithms, a study each (default: the six distributional ones, as the paper tuned)")
    p.add_argument("--envs", default=PAPER_ENV, help="environments (default: the paper's tuning task, Humanoid)")
    p.add_argument("--n-quantiles", default=" ".join(map(str, sweep.N_QUANTILES)),
                   help="numbers of quantiles, a study each (default: 7 51 100; td3 and sac have none)")
    p.add_argument("--trials", type=int, default=TRIALS, help="finished or pruned trials per study (default: 105)")
    p.add_argument("--total-timesteps", type=int, default=TOTAL_TIMESTEPS, help="steps of a trial (default: 5e5)")
    p.add_argument("--eval-freq", type=int, default=sweep.EVAL_FREQ, help="evaluate every this many steps (default: 1000)")
    p.add_argument("--eval-episodes", type=int, default=sweep.EVAL_EPISODES, help="episodes per evaluation (default: 5)")
    p.add_argument("--search-space", metavar="FILE", help="JSON or YAML: parameter -> {distribution: log_uniform | "
                   "uniform | int | categorical, low, high | choices} (default: the learning rates)")
    p.add_argument("--sampler-seed", type=int, default=0, help="seeds the TPE sampler (each worker, and each rerun, draws from its own seed derived from it)")
    p.add_argument("--storage", help="optuna storage: sqlite:///FILE, postgresql://..., mysql://..., or journal:FILE "
                   "(default: sqlite:///OUTPUT_DIR/tune.db)")
    p.add_argument("--output-dir", default="runs/tune", help="folder of the studies' trials (default: runs/tune)")
    p.add_argument("--stale-after", type=float, default=STALE_S, metavar="SECONDS",
                   help="a running trial whose worker has not beaten for this long is queued again (default: 300)")
    p.add_argument("--report", action="store_true", help="write the tables and figures of the studies, run nothing")
    p.add_argument("--python", default=sys.executable, help="interpreter that runs the scripts (default: this one)")
    p.add_argument("--algos-dir", default=str(REPO_ROOT / "algos"), help="folder of the scripts (default: algos/)")
    p.add_argument("--jobs", type=int, default=None,
                   help="parallel workers: on this machine (default: one per core), or SLURM array tasks (default 1)")
    p.add_argument("--threads", type=int, default=None, help="torch threads per trial (default: cores / jobs)")
    slurm = p.add_argument_group("on a SLURM cluster: --jobs workers as one job array (values go to sbatch)")
    slurm.add_argument("--slurm", action="store_true", help="submit the workers through sbatch")
    sweep.add_sbatch_flags(slurm)
    p.add_argument("--worker", metavar="CONFIG", help=argparse.SUPPRESS)  # a worker process / array task
    p.add_argument("--worker-index", type=int, default=None, help=argparse.SUPPRESS)
    return p.parse_args(argv), extra


def make_config(args, extra: list) -> dict:
    """Everything a worker needs, from the flags; every check before anything is written."""
    algos, envs = args.algos.split(), args.envs.split()
    if not algos or not envs:
        raise UserError("--algos and --envs must name at least one algorithm and environment")
    n_quantiles = sweep.parse_ints(args.n_quantiles, "--n-quantiles")
    for flag in ["trials", "total_timesteps", "eval_freq", "eval_episodes"]:
        if getattr(args, flag) < 1:
            raise UserError(f"--{flag.replace('_', '-')} must be at least 1")
    if not args.stale_after >= 1:
        raise UserError("--stale-after must be at least 1 second")
    if args.total_timesteps < args.eval_freq:
        raise UserError(f"--total-timesteps {args.total_timesteps} is below --eval-freq {args.eval_freq}: "
                        "a trial would have no evaluation to score")
    file_space = read_space_file(args.search_space) if args.search_space else None
    given = {word.split("=")[0][2:].replace("-", "_") for word in extra if word.startswith("--")}
    given |= {name[3:] for name in given if name.startswith("no_")}
    studies = []
    for algo in algos:
        script = Path(args.algos_dir) / f"{algo}.py"
        if not script.exists():
            raise UserError(f"no script {script}")
        flags = script_defaults(script)
        space = file_space if file_space is not None else default_space(algo)
        if file_space is not None:  # a file names what all its studies tune; FQF's fpn rate only where it exists
            space = {k: v for k, v in space.items() if k in flags or not k.startswith("fpn_")}
        check_space(space, algo, flags, args.search_space or "the default search space")
        clash = sorted((given & set(space)) | (given & CONTROLLED))
        if clash:
            raise UserError(f"--{clash[0].replace('_', '-')} after -- is set by the tuner "
                            f"({'tuned' if clash[0] in space else 'per trial'}); leave it out")
        for env in envs:
            for n in ([None] if algo in sweep.EXPECTED_VALUE else n_quantiles):
                studies.append({"name": study_name(env, algo, n), "env": env, "algo": algo, "n_quantiles": n,
                                "space": space, "defaults": {k: flags[k] for k in space}})
    out = os.path.abspath(args.output_dir)
    return {"output_dir": out, "storage": args.storage or f"sqlite:///{out}/tune.db", "trials": args.trials,
            "total_timesteps": args.total_timesteps, "eval_freq": args.eval_freq,
            "eval_episodes": args.eval_episodes, "extra_args": extra, "sampler_seed": args.sampler_seed,
            "stale_after": args.stale_after,
            "python": os.path.abspath(args.python) if os.sep in args.python else args.python,
            "algos_dir": os.path.abspath(args.algos_dir), "studies": studies}


def main(argv=None) -> int:
    args, extra = parse_args(sys.argv[1:] if argv is None else argv)
    if args.worker:  # a worker: locally, or a SLURM array task
        with open(args.worker) as f:
            config = json.load(f)
        index = args.worker_index if args.worker_index is not None else int(os.environ.get("SLURM_ARRAY_TASK_ID", 0))
        threads = args.threads or int(os.environ.get("SLURM_CPUS_PER_TASK", "1"))
        return work(config, index, threads)

    config = make_config(args, extra)
    cores = sweep.usable_cores()
    jobs = args.jobs if args.jobs is not None else (1 if args.slurm else cores)
    threads = args.threads if args.threads is not None else max(1, cores // max(jobs, 1))
    if jobs < 1 or threads < 1:
        raise UserError("--jobs and --threads must be at least 1")
    Path(config["output_dir"]).mkdir(parents=True, exist_ok=True)  # the default storage's folder
    quiet_optuna()
    prepare_studies(config, create=not args.report)
    if args.report:
        return report.write(config)
    config_path = Path(config["output_dir"]) / "tune.json"
    config_path.parent.mkdir(parents=True, exist_ok=True)
    with open(config_path, "w") as f:
        json.dump(config, f, indent=1)
    if args.slurm:
        return submit_slurm(args, config, config_path)
    code = run_local(config, config_path, jobs, threads)
    report.write(config)
    if code == 130:
        print("interrupted: run the same command again to continue (queued trials resume from their checkpoints)")
    return code


if __name__ == "__main__":
    exit_with(main)
