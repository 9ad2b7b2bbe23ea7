"""The seed sweeps of benchmark.sh: which runs there are, their commands, and running them, on this
machine or as one SLURM job array.

    python bench/sweep/sweep.py [flags] [-- flags for the scripts]     (benchmark.sh calls this)

A sweep is algorithms x environments x numbers of quantiles x seeds; an expected-value baseline
(td3, sac: no quantiles) runs once per environment and seed, without --n-quantiles. Each run writes
its own folder OUTPUT_DIR/<env>__<algo>__N<n>__s<seed>/, a baseline's OUTPUT_DIR/<env>__<algo>__s<seed>/
(utils.naming.run_name's spelling, without its time stamp; the algorithm's script writes config.json,
eval.csv, ..., and summary.json when it has finished). The rules, the same locally and on SLURM:
- a folder with summary.json is a finished run: it is never run again, unless the sweep asks for
  more steps than it has: the same command with a larger --total-timesteps continues every run of
  the folder from its last checkpoint (a smaller one is refused);
- every other run is started with --resume: it continues from its checkpoint.pt if it has one, and
  starts fresh if not. So after Ctrl-C, a reboot, or a preempted SLURM task, running the same
  command again picks up exactly what is missing;
- a run's stdout and stderr are appended to its run.log; a run that exits non-zero gets a
  failed.json (exit status and the end of the log) and the sweep goes on with the others; the next
  sweep tries it again (and removes failed.json once it finishes);
- a lock file (<run>/.lock, held while the run's process lives) keeps two sweeps from running the
  same run at once;
- on a machine with several GPUs, a local sweep gives each run one of them (CUDA_VISIBLE_DEVICES,
  the least busy, round robin; gpu_slots says how they are found);
- OUTPUT_DIR/sweep.json records the settings every run of the folder shares (steps, evaluation,
  extra flags) and the runs asked for; a sweep with other settings into the same folder is refused,
  so one folder never mixes configurations (the calibration flags, which change no run, may change:
  MEASUREMENT_FLAGS; sweep.json keeps the latest).
"""

import argparse
import fcntl
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

REPO_ROOT = Path(__file__).resolve().parents[2]
if str(REPO_ROOT) not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, str(REPO_ROOT))
from bench.errors import UserError, exit_with  # noqa: E402

# The paper's sweep (section 4): 8 algorithms x 3 environments x 10 seeds, 1e6 steps, 5 deterministic
# evaluation episodes every 1000 steps; the six distributional ones at 3 resolutions each, the two
# expected-value baselines ("the standard, non-distributional versions") once: 6 x 3 x 3 x 10 + 2 x 3 x 10
# = 600 runs.
ALGOS = ["td3", "td3_qr", "td3_iqn", "td3_fqf", "sac", "sac_qr", "sac_iqn", "sac_fqf"]
# The scripts without quantiles: no N (their Args.REFUSED refuses --n-quantiles; tests check it), and
# the distributional flags they refuse (Args.REFUSED), and --risk but neutral: given after --, every
# run of theirs would fail, so the sweep refuses them at once
EXPECTED_VALUE = {"td3", "sac"}
QUANTILE_FLAGS = {"--n-quantiles", "--kappa", "--n-target-quantiles", "--n-policy-quantiles", "--fraction-sampling",
                  "--tau-sampling", "--tau-sampling-target", "--target-atom-weights"}
ENVS = ["AntBulletEnv-v0", "HopperBulletEnv-v0", "HumanoidBulletEnv-v0"]
N_QUANTILES = [7, 51, 100]
SEEDS = 10
TOTAL_TIMESTEPS = 1_000_000
EVAL_FREQ = 1000
EVAL_EPISODES = 5

LOG_TAIL_LINES = 20  # lines of a failed run's log kept in its failed.json


@dataclass(frozen=True)
class Run:
    env: str
    algo: str
    n_quantiles: int | None  # None: an expected-value baseline
    seed: int

    @property
    def name(self) -> str:
        """The run's folder name: says environment, algorithm, N (a baseline has none) and seed;
        utils.naming.run_name's spelling without its time stamp (not imported: it needs gymnasium)."""
        env = self.env.replace(":", "_").replace("/", "_")
        n = "" if self.n_quantiles is None else f"__N{self.n_quantiles}"
        return f"{env}__{self.algo}{n}__s{self.seed}"


@dataclass
class Settings:
    """What every run of a sweep shares: the flags its command gets besides env, algo, N and seed."""

    output_dir: str
    total_timesteps: int
    eval_freq: int
    eval_episodes: int
    extra_args: list
    python: str
    algos_dir: str

    def run_dir(self, run: Run) -> Path:
        return Path(self.output_dir) / run.name

    def command(self, run: Run, threads: int) -> list:
        """The command line of one run."""
        n = [] if run.n_quantiles is None else ["--n-quantiles", str(run.n_quantiles)]
        return [
            self.python, str(Path(self.algos_dir) / f"{run.algo}.py"),
            "--env", run.env, *n, "--seed", str(run.seed),
            "--total-timesteps", str(self.total_timesteps),
            "--eval-freq", str(self.eval_freq), "--eval-episodes", str(self.eval_episodes),
            "--output-dir", self.output_dir, "--run-name", run.name,
            "--resume", "--no-progress", "--threads", str(threads),
            *self.extra_args,
        ]

    def shared(self) -> dict:
        """The settings that must agree between all sweeps into one folder (but the steps, and the
        measurement flags among extra_args: agree())."""
        return {"total_timesteps": self.total_timesteps, "eval_freq": self.eval_freq,
                "eval_episodes": self.eval_episodes, "extra_args": self.extra_args}


# Flags that change what a run measures, not the run: calibration draws on its own environment and
# generators, and eval.csv is the same with it and without (tests/test_calibration.py). A sweep continued
# with other values of them (a 200k-step continuation calibrating every 10k steps) is the same sweep.
MEASUREMENT_FLAGS = ("--calibration-freq", "--calibration-episodes")


def without_measurement_flags(extra: list) -> list:
    """extra_args less MEASUREMENT_FLAGS and their values (`--flag V` or `--flag=V`)."""
    kept, skip_value = [], False
    for arg in extra:
        if skip_value:
            skip_value = False
        elif arg.partition("=")[0] in MEASUREMENT_FLAGS:
            skip_value = "=" not in arg
        else:
            kept.append(arg)
    return kept


def agree(old: dict, new: dict) -> bool:
    """Two sweeps' shared() settings may share a folder: the same but for the steps and the measurement flags."""
    def key(settings):
        return {**{k: v for k, v in settings.items() if k != "total_timesteps"},
                "extra_args": without_measurement_flags(settings["extra_args"])}
    return key(old) == key(new)


# ---------------------------------------------------------------------------------------------
# The run matrix
# ---------------------------------------------------------------------------------------------


def plural(count: int, noun: str) -> str:
    """1 run, 2 runs."""
    return f"{count} {noun}" if count == 1 else f"{count} {noun}s"


def parse_seeds(text: str) -> list:
    """'10' -> seeds 1..10; otherwise a list of seeds and ranges: '3 7', '11-20'."""
    words = text.replace(",", " ").split()
    try:
        if len(words) == 1 and "-" not in words[0]:
            count = int(words[0])
            if count < 1:
                raise ValueError
            return list(range(1, count + 1))
        seeds = []
        for word in words:
            first, _, last = word.partition("-")
            seeds += range(int(first), int(last or first) + 1)
    except ValueError:
        raise UserError(f"--seeds takes a count (10: seeds 1..10) or a list of seeds and ranges ('11-20'), got {text!r}")
    if not seeds:
        raise UserError(f"--seeds {text!r} names no seed")
    return sorted(set(seeds))


def parse_ints(text: str, flag: str) -> list:
    try:
        values = [int(word) for word in text.replace(",", " ").split()]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise UserError(f"{flag} takes positive integers, got {text!r}")
    return values


def run_matrix(algos, envs, n_quantiles, seeds) -> list:
    """Every combination, environment-major (so a partial sweep covers whole environments first); an
    expected-value algorithm (EXPECTED_VALUE) once per environment and seed, with no N."""
    return [Run(env, algo, n, seed) for env in envs for algo in algos
            for n in ([None] if algo in EXPECTED_VALUE else n_quantiles) for seed in seeds]


def refused_extra_args(algos: list, extra: list) -> list:
    """The flags after -- that the expected-value scripts among `algos` refuse (QUANTILE_FLAGS, and
    --risk unless neutral): [] when there is none, or no such script."""
    if not set(algos) & EXPECTED_VALUE:
        return []
    refused = []
    for i, arg in enumerate(extra):
        flag, eq, value = arg.partition("=")
        if flag == "--risk":
            value = value if eq else (extra[i + 1] if i + 1 < len(extra) else "")
            if value != "neutral":
                refused.append(flag)
        elif flag in QUANTILE_FLAGS:
            refused.append(flag)
    return refused


def run_state(run_dir: Path, total_timesteps: Optional[int] = None) -> str:
    """'finished' (summary.json, of total_timesteps steps when given), 'failed' (failed.json of the last
    try), 'started' (a folder; a finished run of fewer steps, to continue) or 'new'."""
    summary = run_dir / "summary.json"
    if summary.exists():
        if total_timesteps is None or json.loads(summary.read_text()).get("steps", total_timesteps) >= total_timesteps:
            return "finished"
        return "started"
    if (run_dir / "failed.json").exists():
        return "failed"
    return "started" if run_dir.exists() else "new"


def record_sweep(settings: Settings, runs: list):
    """Write or extend OUTPUT_DIR/sweep.json; refuse a folder whose runs used other settings."""
    path = Path(settings.output_dir) / "sweep.json"
    names = [run.name for run in runs]
    if path.exists():
        with open(path) as f:
            old = json.load(f)
        if not agree(old["settings"], settings.shared()):
            raise UserError(f"{settings.output_dir} holds a sweep with other settings {old['settings']}, "
                            f"not {settings.shared()}: use another --output-dir")
        if settings.total_timesteps < old["settings"]["total_timesteps"]:  # a larger total continues the runs
            raise UserError(f"{settings.output_dir} holds a sweep of {old['settings']['total_timesteps']} steps: "
                            f"--total-timesteps {settings.total_timesteps} is fewer (a larger one continues it)")
        names = old["runs"] + [name for name in names if name not in old["runs"]]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    with open(tmp, "w") as f:
        json.dump({"settings": settings.shared(), "runs": names}, f, indent=1)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# One run: lock, log, start, and what its exit means
# ---------------------------------------------------------------------------------------------


def lock_run(run_dir: Path):
    """An exclusive lock on <run>/.lock, or None when another sweep holds it (that run is running)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / ".lock", os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    except OSError:
        pass  # a file system without flock (some network mounts): go on unlocked
    return fd


# A run stopped by one of these exit statuses was interrupted (Ctrl-C, kill, scancel, preemption,
# a time limit), not failed: it gets no failed.json, and resumes from its checkpoint next time.
INTERRUPTED = {-signal.SIGINT, -signal.SIGTERM, -signal.SIGHUP, 128 + signal.SIGINT, 128 + signal.SIGTERM}


class StopSignal:
    """Catches SIGINT (Ctrl-C), SIGTERM and SIGHUP: `.name` is the signal's name once one came."""

    def __init__(self):
        self.name = None
        for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(signum, self.catch)

    def catch(self, signum, frame):
        self.name = signal.Signals(signum).name


class Attempt:
    """One try of one run: its process, its log, and the bookkeeping when it ends."""

    def __init__(self, run: Run, settings: Settings, threads: int, lock_fd: int, gpu: str | None = None):
        """gpu: the run's CUDA_VISIBLE_DEVICES (None: the sweep's environment, unchanged)."""
        self.run, self.run_dir, self.gpu = run, settings.run_dir(run), gpu
        self.log_path = self.run_dir / "run.log"
        cmd = settings.command(run, threads)
        env = None if gpu is None else {**os.environ, "CUDA_VISIBLE_DEVICES": gpu}
        self.log = open(self.log_path, "a")
        how = "resume from checkpoint.pt" if (self.run_dir / "checkpoint.pt").exists() else "start"
        where = "" if gpu is None else f"CUDA_VISIBLE_DEVICES={gpu} "
        self.log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {how}: {where}{shlex.join(cmd)}\n")
        self.log.flush()
        self.start = time.time()
        # the child inherits the lock: it stays held while the run lives, even if this sweep dies
        try:
            self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, pass_fds=(lock_fd,), env=env)
        except OSError as e:
            raise UserError(f"cannot start {cmd[0]}: {e.strerror}") from None
        finally:
            os.close(lock_fd)

    def stop(self):
        """Interrupt the run as Ctrl-C would (it keeps its checkpoint); kill it if it hangs."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} stopped by the sweep (interrupted)\n")
        self.log.close()

    def finish(self, returncode: int) -> str:
        """Record how the run ended: returns 'finished', 'interrupted' or 'failed'."""
        seconds = time.time() - self.start
        self.log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} exit {returncode} after {seconds:.1f} s\n")
        self.log.close()
        failed = self.run_dir / "failed.json"
        if returncode == 0 and (self.run_dir / "summary.json").exists():
            failed.unlink(missing_ok=True)
            return "finished"
        if returncode in INTERRUPTED:
            return "interrupted"
        with open(self.log_path, errors="replace") as f:
            tail = f.readlines()[-LOG_TAIL_LINES:]
        if returncode == 0:
            tail.append("(exit 0, but the run wrote no summary.json)\n")
        with open(failed, "w") as f:
            json.dump({"exit_code": returncode, "time": time.strftime("%Y-%m-%d %H:%M:%S"),
                       "log": str(self.log_path), "log_tail": [line.rstrip("\n") for line in tail]}, f, indent=1)
        return "failed"

    def why_failed(self) -> str:
        with open(self.run_dir / "failed.json") as f:
            record = json.load(f)
        errors = [line for line in record["log_tail"] if line.startswith("error") or "Error" in line]
        last = (errors or record["log_tail"] or ["(empty log)"])[-1]
        return f"exit {record['exit_code']}: {last.strip()}"


# ---------------------------------------------------------------------------------------------
# Local sweep: K runs at a time
# ---------------------------------------------------------------------------------------------


def gpu_slots(extra_args: list) -> list:
    """The CUDA_VISIBLE_DEVICES values a local sweep spreads its runs over, one per GPU; [] (every
    run inherits the sweep's environment) unless there are several GPUs for the scripts to use.

    Several devices named in CUDA_VISIBLE_DEVICES are those; one named (or none, or the scripts
    given --no-cuda) means no spreading. Unset, the GPUs are counted with `nvidia-smi -L` (a line
    "GPU i: ..." per device, what CUDA enumerates then): milliseconds, where asking torch here would
    import it (seconds) and initialise CUDA in the sweep's process. A machine without nvidia-smi (no
    NVIDIA driver; ROCm) is not spread: set CUDA_VISIBLE_DEVICES=0,1,... there to spread it."""
    cuda_flags = [arg for arg in extra_args if arg in ("--cuda", "--no-cuda")]
    if cuda_flags and cuda_flags[-1] == "--no-cuda":
        return []
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        devices = [device.strip() for device in visible.split(",") if device.strip()]
        return devices if len(devices) > 1 else []
    try:
        listing = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return []
    if listing.returncode != 0:
        return []
    count = sum(1 for line in listing.stdout.splitlines() if line.startswith("GPU "))
    return [str(i) for i in range(count)] if count > 1 else []


def next_gpu(gpus: list, running: list, turn: int) -> int:
    """Index in gpus of the next run's GPU: one with the fewest running runs, ties taken round robin
    from `turn` (runs end at different times: plain turns would stack runs on one GPU)."""
    order = [(turn + k) % len(gpus) for k in range(len(gpus))]
    busy = [attempt.gpu for attempt in running]
    return min(order, key=lambda i: busy.count(gpus[i]))


def run_local(runs: list, settings: Settings, jobs: int, threads: int, gpus: list = ()) -> int:
    """Run every unfinished run, `jobs` at a time, spread over `gpus` (gpu_slots) if any.
    Returns the exit status of the sweep."""
    todo = [run for run in runs if run_state(settings.run_dir(run), settings.total_timesteps) != "finished"]
    print(f"{plural(len(runs), 'run')}: {len(runs) - len(todo)} finished already, {len(todo)} to run, "
          f"{jobs} at a time with {threads} torch thread(s) each; outputs in {settings.output_dir}", flush=True)
    if gpus:
        print(f"spread over {len(gpus)} GPUs: each run gets CUDA_VISIBLE_DEVICES={' or '.join(gpus)}", flush=True)
    ended = {"finished": [], "failed": [], "interrupted": [], "busy": []}
    running = []
    turn = 0
    stop = StopSignal()
    while (todo or running) and not stop.name:
        while todo and len(running) < jobs and not stop.name:
            run = todo.pop(0)
            lock_fd = lock_run(settings.run_dir(run))
            if lock_fd is None:
                ended["busy"].append(run)
                print(f"  skipped {run.name}: another sweep is running it", flush=True)
                continue
            how = "resumed" if (settings.run_dir(run) / "checkpoint.pt").exists() else "started"
            gpu = None
            if gpus:
                index = next_gpu(gpus, running, turn)
                gpu, turn = gpus[index], index + 1
            running.append(Attempt(run, settings, threads, lock_fd, gpu))
            print(f"  {how} {run.name}" + ("" if gpu is None else f" on GPU {gpu}"), flush=True)
        for attempt in [a for a in running if a.proc.poll() is not None]:
            running.remove(attempt)
            state = attempt.finish(attempt.proc.returncode)
            ended[state].append(attempt.run)
            if state == "failed":
                print(f"  FAILED {attempt.run.name} ({attempt.why_failed()}); log: {attempt.log_path}", flush=True)
            else:
                print(f"  {state} {attempt.run.name} after {time.time() - attempt.start:.0f} s", flush=True)
        time.sleep(0.2)

    if stop.name:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the clean-up short
        print(f"{stop.name}: stopping {len(running)} running run(s); they keep their checkpoints", flush=True)
        for attempt in running:
            attempt.stop()
    print(f"{'interrupted' if stop.name else 'done'}: {len(ended['finished'])} finished now, "
          f"{len(ended['failed'])} failed, {len(ended['interrupted']) + len(running)} interrupted, "
          f"{len(ended['busy'])} left to another sweep", flush=True)
    for run in ended["failed"]:
        print(f"  failed: {run.name}, log {settings.run_dir(run) / 'run.log'}")
    if stop.name or ended["failed"] or ended["interrupted"]:
        print("run the same command again to continue (finished runs are skipped, the others resume)")
    if stop.name:
        return 130
    return 1 if ended["failed"] or ended["interrupted"] else 0


# ---------------------------------------------------------------------------------------------
# SLURM: one job array, one task per unfinished run
# ---------------------------------------------------------------------------------------------


def sbatch_array(args, output_dir: str, n_tasks: int, task: list) -> list:
    """`sbatch ... TEMPLATE TASK...`: a job array of n_tasks tasks, each running the command `task`
    (the template's last line runs its arguments); its logs in OUTPUT_DIR/slurm/. bench/tuning/tune.py's
    workers are submitted with it too."""
    limit = f"%{args.array_parallel}" if args.array_parallel else ""
    cmd = ["sbatch", "--parsable", f"--array=0-{n_tasks - 1}{limit}",
           f"--output={Path(output_dir).resolve() / 'slurm' / '%A_%a.out'}"]
    for flag in ["partition", "time", "cpus_per_task", "gpus", "account", "mem", "qos"]:
        value = getattr(args, flag)
        if value is not None:
            cmd.append(f"--{flag.replace('_', '-')}={value}")
    cmd += shlex.split(args.sbatch_args or "")
    return cmd + [str(Path(args.template).resolve()), *task]


def submit(cmd: list) -> str:
    """Run an sbatch command line (sbatch_array's); returns the job id."""
    try:
        result = subprocess.run(cmd, capture_output=True, text=True)
    except FileNotFoundError:
        raise UserError("sbatch not found: --slurm needs a SLURM cluster's client tools")
    if result.returncode != 0:
        raise UserError(f"sbatch failed: {result.stderr.strip()}")
    return result.stdout.strip().split(";")[0]


def sbatch_command(args, settings: Settings, n_tasks: int, manifest: Path) -> list:
    """`sbatch ... TEMPLATE python bench/sweep/sweep.py --slurm-task MANIFEST`: task i runs run i."""
    return sbatch_array(args, settings.output_dir, n_tasks,
                        [settings.python, str(Path(__file__).resolve()), "--slurm-task", str(manifest)])


def submit_slurm(args, runs: list, settings: Settings) -> int:
    todo = [run for run in runs if run_state(settings.run_dir(run), settings.total_timesteps) != "finished"]
    print(f"{plural(len(runs), 'run')}: {len(runs) - len(todo)} finished already, {len(todo)} to submit", flush=True)
    if not todo:
        return 0
    slurm_dir = Path(settings.output_dir).resolve() / "slurm"
    slurm_dir.mkdir(parents=True, exist_ok=True)
    manifest = slurm_dir / f"array-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.json"
    with open(manifest, "w") as f:
        json.dump({"settings": asdict(settings), "runs": [asdict(run) for run in todo]}, f, indent=1)
    job_id = submit(sbatch_command(args, settings, len(todo), manifest))
    print(f"submitted job array {job_id}: {len(todo)} tasks (task i runs run i of {manifest})\n"
          f"  watch it:  squeue -j {job_id}    task logs: {slurm_dir}/{job_id}_<task>.out, run logs: <run>/run.log\n"
          f"  when it is done:  ./benchmark.sh --plot {settings.output_dir}\n"
          f"  to pick up whatever did not finish (time limit, failure), submit the same command again")
    return 0


def slurm_task(manifest: str) -> int:
    """Inside a SLURM array task: run run number $SLURM_ARRAY_TASK_ID of the manifest, with the
    task's CPUs as torch threads. A requeued or preempted task comes here again and resumes."""
    with open(manifest) as f:
        spec = json.load(f)
    index = os.environ.get("SLURM_ARRAY_TASK_ID")
    if index is None:
        raise UserError("--slurm-task runs inside a SLURM array task (SLURM_ARRAY_TASK_ID is not set)")
    run = Run(**spec["runs"][int(index)])
    settings = Settings(**spec["settings"])
    threads = int(os.environ.get("SLURM_CPUS_PER_TASK", "1"))
    print(f"task {index}: {run.name} on {os.uname().nodename}, {threads} thread(s)", flush=True)
    if run_state(settings.run_dir(run), settings.total_timesteps) == "finished":
        print("finished already: nothing to do")
        return 0
    lock_fd = lock_run(settings.run_dir(run))
    if lock_fd is None:
        print("another sweep is running this run: nothing to do")
        return 0
    stop = StopSignal()  # scancel, preemption, requeue, time limit: stop; the run resumes next time
    attempt = Attempt(run, settings, threads, lock_fd)
    while attempt.proc.poll() is None and not stop.name:
        time.sleep(0.5)
    if stop.name:
        print(f"{stop.name}: stopping the run; it resumes from its checkpoint when it runs again", flush=True)
        attempt.stop()
        return 128 + signal.Signals[stop.name]
    state = attempt.finish(attempt.proc.returncode)
    print(f"{run.name}: {state}" + (f" ({attempt.why_failed()})" if state == "failed" else ""))
    return 0 if state == "finished" else 1


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def split_extra(argv: list) -> tuple:
    """(the flags before a lone `--`, the flags after it: for every script, unchanged)."""
    if "--" not in argv:
        return argv, []
    i = argv.index("--")
    return argv[:i], argv[i + 1:]


def parse_args(argv):
    """The sweep's flags; everything after a lone `--` goes to every script unchanged."""
    argv, extra = split_extra(argv)
    p = argparse.ArgumentParser(
        prog="benchmark.sh", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Seed sweeps of the algos/ scripts (defaults: the paper's sweep, 600 runs), on this "
                    "machine or as a SLURM job array. Finished runs are skipped and unfinished ones resumed, "
                    "so the same command, run again, picks up what is missing.",
        epilog="other modes:  benchmark.sh --plot DIR [DIR ...] [--out FIGDIR]   figures and tables of sweeps\n"
               "              benchmark.sh --speed [args]                              steps/s of every script (bench/speed/speed.py)\n"
               "flags after a lone -- go to every script, e.g.  benchmark.sh -- --hidden-dim 64")
    p.add_argument("--algos", default=" ".join(ALGOS),
                   help="algorithms, i.e. scripts algos/<name>.py (default: all eight, the six distributional "
                        "ones and the expected-value td3 and sac)")
    p.add_argument("--envs", default=" ".join(ENVS), help="environments (default: the paper's three)")
    p.add_argument("--n-quantiles", default=" ".join(map(str, N_QUANTILES)),
                   help="numbers of quantiles (default: 7 51 100); td3 and sac have none: one run per env and seed")
    p.add_argument("--seeds", default=str(SEEDS), help="K: seeds 1..K; or a list of seeds and ranges, '11-20' (default: 10)")
    p.add_argument("--total-timesteps", type=int, default=TOTAL_TIMESTEPS, help="steps of each run (default: 1e6)")
    p.add_argument("--eval-freq", type=int, default=EVAL_FREQ, help="evaluate every this many steps (default: 1000)")
    p.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES, help="episodes per evaluation (default: 5)")
    p.add_argument("--output-dir", default="runs/benchmark", help="folder of the run folders (default: runs/benchmark)")
    p.add_argument("--dry-run", action="store_true", help="print one command per run that would run, and run nothing")
    p.add_argument("--python", default=sys.executable, help="interpreter that runs the scripts (default: this one)")
    p.add_argument("--algos-dir", default=str(REPO_ROOT / "algos"), help="folder of the scripts (default: algos/)")
    local = p.add_argument_group("on this machine")
    local.add_argument("--jobs", type=int, default=None, help="runs at a time (default: one per core)")
    local.add_argument("--threads", type=int, default=None, help="torch threads per run (default: cores / jobs)")
    slurm = p.add_argument_group("on a SLURM cluster (values go to sbatch; unset ones are the cluster's defaults)")
    slurm.add_argument("--slurm", action="store_true", help="submit the unfinished runs as one job array through sbatch")
    add_sbatch_flags(slurm)
    p.add_argument("--slurm-task", metavar="MANIFEST", help=argparse.SUPPRESS)  # inside an array task
    args = p.parse_args(argv)
    return args, extra


def add_sbatch_flags(slurm):
    """The flags that go to sbatch (sbatch_array reads them); bench/tuning/tune.py has them too."""
    slurm.add_argument("--partition")
    slurm.add_argument("--time", help="time limit of each task, e.g. 24:00:00")
    slurm.add_argument("--cpus-per-task", type=int, help="CPUs of each task; its run gets as many torch threads")
    slurm.add_argument("--gpus", help="GPUs of each task, e.g. 1")
    slurm.add_argument("--account")
    slurm.add_argument("--mem", help="memory of each task, e.g. 8G")
    slurm.add_argument("--qos")
    slurm.add_argument("--array-parallel", type=int, help="at most this many tasks at once (sbatch --array=...%%K)")
    slurm.add_argument("--sbatch-args", help="more sbatch flags, one string: '--constraint=a100 --nice=10'")
    slurm.add_argument("--template", default=str(Path(__file__).parent / "slurm_job.sh"),
                       help="job script to submit; copy bench/sweep/slurm_job.sh and edit it (module loads, venv)")


def main(argv=None) -> int:
    args, extra = parse_args(sys.argv[1:] if argv is None else argv)
    if args.slurm_task:
        return slurm_task(args.slurm_task)

    algos = args.algos.split()
    envs = args.envs.split()
    n_quantiles = parse_ints(args.n_quantiles, "--n-quantiles")
    seeds = parse_seeds(args.seeds)
    for flag in ["total_timesteps", "eval_freq", "eval_episodes"]:
        if getattr(args, flag) < 1:
            raise UserError(f"--{flag.replace('_', '-')} must be at least 1")
    if not algos or not envs:
        raise UserError("--algos and --envs must name at least one algorithm and environment")
    refused = refused_extra_args(algos, extra)
    if refused:
        baselines = [a for a in algos if a in EXPECTED_VALUE]
        one = len(baselines) == 1
        raise UserError(f"{', '.join(refused)} after -- would go to {' and '.join(baselines)} too, which "
                        f"refuse{'s' if one else ''} {'it' if len(refused) == 1 else 'them'} (no quantiles): sweep {'it' if one else 'them'} "
                        f"into another --output-dir")
    missing = [algo for algo in algos if not (Path(args.algos_dir) / f"{algo}.py").exists()]
    if missing:
        message = f"no script {', '.join(str(Path(args.algos_dir) / f'{a}.py') for a in missing)}"
        if not args.dry_run:
            raise UserError(message)
        print(f"warning: {message}", file=sys.stderr)
    settings = Settings(output_dir=os.path.abspath(args.output_dir), total_timesteps=args.total_timesteps,
                        eval_freq=args.eval_freq, eval_episodes=args.eval_episodes, extra_args=extra,
                        # absolute paths: SLURM tasks start elsewhere ('python' alone is looked up in PATH)
                        python=os.path.abspath(args.python) if os.sep in args.python else args.python,
                        algos_dir=os.path.abspath(args.algos_dir))
    runs = run_matrix(algos, envs, n_quantiles, seeds)

    cores = usable_cores()
    if args.slurm:
        threads = args.cpus_per_task or 1
    else:
        jobs = cores if args.jobs is None else args.jobs
        threads = max(1, cores // max(jobs, 1)) if args.threads is None else args.threads
        if jobs < 1 or threads < 1:
            raise UserError("--jobs and --threads must be at least 1")

    if args.dry_run:
        todo = [run for run in runs if run_state(settings.run_dir(run), settings.total_timesteps) != "finished"]
        if args.slurm and todo:
            manifest = Path(settings.output_dir) / "slurm" / "MANIFEST.json"
            print("# " + shlex.join(sbatch_command(args, settings, len(todo), manifest)))
        for run in todo:
            print(shlex.join(settings.command(run, threads)))
        print(f"# {plural(len(runs), 'run')}: {len(runs) - len(todo)} finished already (skipped), {len(todo)} to run",
              file=sys.stderr)
        return 0

    record_sweep(settings, runs)
    if args.slurm:
        return submit_slurm(args, runs, settings)
    return run_local(runs, settings, jobs, threads, gpu_slots(extra) if jobs > 1 else [])


if __name__ == "__main__":
    exit_with(main)
