"""Shared fixtures of the test suite: which scripts are tested, how they are imported and run.

The machinery of algos/utils and algos/tasks is tested once, on its modules (tests/test_run.py,
test_checkpoint.py, test_stochastic.py, test_calibration.py, test_risk.py, ...); what differs per
script (the losses, targets, fractions, the update, learning, the command line, bad input, resume)
is parametrized over the script names in ALGOS (or the TD3 / SAC / QR subsets derived from it).

    python -m pytest -q -n 2 tests   (from the repository root; without -n 2: the same tests in one process)
"""

import contextlib
import csv
import importlib.util
import io
import json
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent

# Under -n 2 each worker takes the next test file whenever it runs out (pytest.ini: --dist loadfile, and
# --no-loadscope-reorder keeps this order): the longest files first, so that the two workers end
# together instead of one waiting while the other compiles the updates (about 4 minutes cold).
# test_risk.py makes risky_runs before test_calibration.py, which shares it, comes up.
LONGEST_FILES_FIRST = ["test_compiled_update.py", "test_benchmark.py", "test_tune.py", "test_baselines.py",
                       "test_end_to_end.py", "test_bullet_tasks.py", "test_evaluate.py", "test_risk.py"]


def pytest_configure(config):
    # under -n 2 each worker has one core of the two: torch's default of one thread per core in both
    # would put four threads on two cores, and small tensors then wait on each other's hand-offs
    if os.environ.get("PYTEST_XDIST_WORKER"):
        import torch

        torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file's own order kept

if str(REPO_ROOT) not in sys.path:  # `tests.nan_env` must be importable however pytest is started
    sys.path.insert(0, str(REPO_ROOT))
if str(REPO_ROOT / "algos") not in sys.path:  # and `tasks.risky`, as for a script, whose folder is on sys.path
    sys.path.insert(1, str(REPO_ROOT / "algos"))

ALGOS = ["td3_qr", "sac_qr", "td3_iqn", "sac_iqn", "td3_fqf", "sac_fqf"]
TD3_ALGOS = [name for name in ALGOS if name.startswith("td3_")]
SAC_ALGOS = [name for name in ALGOS if name.startswith("sac_")]
QR_ALGOS = [name for name in ALGOS if name.endswith("_qr")]  # the ones with fixed_fractions

# Tiny but complete runs: every part of the loop (random steps, updates, logging, evaluation,
# saving) runs in a few seconds on one core. The calibration rollouts (10 per evaluation, up to 688
# steps each) would take longer than such a run: off here, tests/test_calibration.py runs them.
TINY = dict(hidden_dim=32, batch_size=32, learning_starts=50, eval_episodes=1, n_quantiles=5,
            threads=1, progress=False, seed=3, compile=False, calibration_episodes=0)

# End-to-end runs, one per (script, env), shared by all tests of tests/test_end_to_end.py.
# Pendulum runs from the command line (E2E_CLI), 450 steps: two time-limit episode ends (at 200 and
# 400); total_timesteps is not a multiple of eval_freq on purpose. sac_qr's is a process of its own
# (E2E_PROCESS); the others' go through the same main() in this process, sys.argv as a command line
# gives it (a process costs ~5 s here before its first step: importing torch, then torch._dynamo,
# which the first optimiser imports). Hopper (random steps, updates, episodes ended by falls, a
# 3-dimensional action) runs train() in this process. All run
# eagerly: compiling the update costs 20-60 s a script, and tests/test_compiled_update.py runs each
# script's whole loop compiled against eager.
E2E_ENVS = {
    "Pendulum-v1": dict(total_timesteps=450, eval_freq=200),
    "HopperBulletEnv-v0": dict(total_timesteps=300, eval_freq=120),
}
E2E_CLI = {"Pendulum-v1"}
E2E_PROCESS = "sac_qr"
SUBPROCESS_TIMEOUT_S = 300


def broken_compile(fn, **kwargs):
    """A stand-in for torch.compile where compiling fails: the compiled function raises at its first call."""
    def fail(*args):
        raise RuntimeError("no C++ compiler found\nsecond line")
    return fail


def tiny_for(name) -> dict:
    """TINY for one script: the IQN and FQF critics also get a small fraction-embedding width; the
    expected-value td3 and sac no quantiles."""
    script = _script_name(name)
    if script in ("td3", "sac"):
        return {key: value for key, value in TINY.items() if key != "n_quantiles"}
    return dict(TINY) if script.endswith("_qr") else dict(TINY, embedding_dim=32)


def tiny_trained_runs(tmp_path_factory, prefix: str, run_args: dict, default_env: str):
    """get(name, env_id=default_env) -> the folder of a finished tiny run (tiny_for(name) and run_args),
    trained in this process once per (name, env_id) for the fixture that holds `get`."""
    cache = {}

    def get(name, env_id=default_env):
        if (name, env_id) not in cache:
            out = tmp_path_factory.mktemp(f"{prefix}_{name}")
            train_in_process(load_algo(name), dict(tiny_for(name), env=env_id, **run_args, output_dir=str(out),
                                                   run_name="run"))
            cache[name, env_id] = out / "run"
        return cache[name, env_id]

    return get


@pytest.fixture
def tiny_args(algo):
    """A fresh copy of TINY for the script under test: Args overrides for a run of a few seconds."""
    return tiny_for(algo)

_modules = {}


def load_algo(name: str):
    """Import algos/<name>.py by path (once per session); importing must have no side effects."""
    if name not in _modules:
        path = REPO_ROOT / "algos" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(f"algos_{name}", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses and pickling look the module up here
        spec.loader.exec_module(module)
        _modules[name] = module
    return _modules[name]


def _algo_fixture(fixture_name, names):
    @pytest.fixture(name=fixture_name, params=names, ids=names, scope="session")
    def _fixture(request):
        return load_algo(request.param)

    return _fixture


algo = _algo_fixture("algo", ALGOS)
td3_algo = _algo_fixture("td3_algo", TD3_ALGOS)
sac_algo = _algo_fixture("sac_algo", SAC_ALGOS)
qr_algo = _algo_fixture("qr_algo", QR_ALGOS)


def cli_flags(**args) -> list:
    """Args field values as tyro flags: n_quantiles=5 -> --n-quantiles 5, progress=False -> --no-progress."""
    flags = []
    for key, value in args.items():
        flag = key.replace("_", "-")
        if isinstance(value, bool):
            flags.append(f"--{flag}" if value else f"--no-{flag}")
        else:
            flags += [f"--{flag}", str(value)]
    return flags


def _script_name(name_or_module) -> str:
    return name_or_module if isinstance(name_or_module, str) else Path(name_or_module.__file__).stem


def _run_python(path, argv, pythonpath=()) -> subprocess.CompletedProcess:
    """`python path *argv` from the repository root, with `pythonpath` and the root on PYTHONPATH."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([*map(str, pythonpath), str(REPO_ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return subprocess.run([sys.executable, str(path), *map(str, argv)],
                          cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S)


def main_in_process(name, flags: list) -> subprocess.CompletedProcess:
    """`python algos/<name>.py *flags` as its main() runs it, in this process: sys.argv the flags, stdout
    and stderr caught, the exit status main()'s (0 when it returns)."""
    from utils import run as run_module

    module, out, err, argv, code = load_algo(_script_name(name)), io.StringIO(), io.StringIO(), sys.argv, 0
    sys.argv = command = [f"{_script_name(name)}.py", *map(str, flags)]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            run_module.main(module.train, module.Args)
    except SystemExit as e:
        code = e.code
    finally:
        sys.argv = argv
    return subprocess.CompletedProcess(command, code, out.getvalue(), err.getvalue())


def _run_script(name, flags: list, pythonpath=()) -> subprocess.CompletedProcess:
    return _run_python(REPO_ROOT / "algos" / f"{_script_name(name)}.py", flags, pythonpath)


@pytest.fixture(scope="session")
def run_script():
    """run_script(name_or_module, **args) runs `python algos/<name>.py` with those Args as flags, from the
    repository root with the root on PYTHONPATH; returns the CompletedProcess (text stdout/stderr)."""
    return lambda name, **args: _run_script(name, cli_flags(**args))


@pytest.fixture(scope="session")
def run_script_argv():
    """run_script_argv(name, *argv, pythonpath=()) runs `python algos/<name>.py *argv` as run_script
    does, with raw flags (bad values too) and `pythonpath` before the root (a stand-in module)."""
    return lambda name, *argv, pythonpath=(): _run_script(name, list(argv), pythonpath)


@pytest.fixture(scope="session")
def run_evaluate():
    """run_evaluate(*argv) runs `python algos/evaluate.py *argv` as run_script runs a script."""
    return lambda *argv: _run_python(REPO_ROOT / "algos" / "evaluate.py", argv)


@pytest.fixture
def evaluate_here(capsys):
    """evaluate_here(*argv): algos/evaluate.py's main(argv) in this process, as a CompletedProcess (its
    return value the exit status). The checks of what evaluate computes and refuses need no process of
    their own (each costs the ~3 s of importing torch); one run, a refusal and the video stay real ones."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("evaluate_in_process", REPO_ROOT / "algos" / "evaluate.py")
    evaluate = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(evaluate)

    def run(*argv):
        capsys.readouterr()
        code = evaluate.main([str(a) for a in argv])
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(["evaluate.py", *argv], code, out, err)

    return run


def load_bench(name: str):
    """bench.<name> (e.g. "plots.plot"), imported as its package imports it, the project root on sys.path."""
    if str(REPO_ROOT) not in sys.path:
        sys.path.insert(0, str(REPO_ROOT))
    return importlib.import_module(f"bench.{name}")


class Built(Exception):
    """What fake_sb3's stand-in algorithm raises when it is built: its keyword arguments."""


def fake_sb3(monkeypatch, algo: str):
    """stable_baselines3 stand-ins in sys.modules (it need not be installed): building
    stable_baselines3.<algo>(policy, env, **kwargs) raises Built(kwargs)."""
    class FakeAlgo:
        def __init__(self, policy, env, **kwargs):
            raise Built(kwargs)

    sb3 = types.ModuleType("stable_baselines3")
    setattr(sb3, algo, FakeAlgo)
    callbacks = types.ModuleType("stable_baselines3.common.callbacks")
    callbacks.BaseCallback = object
    for name, module in [("stable_baselines3", sb3), ("stable_baselines3.common", types.ModuleType("c")),
                         ("stable_baselines3.common.callbacks", callbacks)]:
        monkeypatch.setitem(sys.modules, name, module)


@pytest.fixture(scope="session")
def assert_error_exit():
    """assert_error_exit(proc, code=None): the process failed with exactly one line on stderr,
    starting with 'error:', and no traceback. Returns that line."""

    def check(proc, code=None):
        assert proc.returncode != 0, f"expected a failure, got exit 0; stdout:\n{proc.stdout}"
        if code is not None:
            assert proc.returncode == code, proc.stderr
        assert "Traceback" not in proc.stderr, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1, f"expected one line on stderr, got:\n{proc.stderr}"
        assert lines[0].startswith("error:"), lines[0]
        return lines[0]

    return check


def write_run_folder(run: Path, config: dict, returns, eval_every=1000, scalars=None, summary=None) -> Path:
    """A run folder as the scripts write it, for the readers of bench/ (plots, peers, experiments):
    config.json, eval.csv (one evaluation of each return every eval_every steps), TensorBoard scalars
    ({tag: [(step, value), ...]}) and, for a finished run, summary.json (summary: its contents)."""
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps(config))
    with open(run / "eval.csv", "w", newline="") as f:
        csv.writer(f).writerows([["step", "mean_return", "std_return", "wall_time"],
                                 *[[eval_every * (k + 1), r, 0.0, float(k)] for k, r in enumerate(returns)]])
    if scalars:
        from torch.utils.tensorboard import SummaryWriter

        with SummaryWriter(str(run)) as writer:
            for tag, points in scalars.items():
                for step, value in points:
                    writer.add_scalar(tag, value, step)
    if summary is not None:
        (run / "summary.json").write_text(json.dumps(summary))
    return run


def read_rows(path) -> list:
    """The rows of a CSV log (eval.csv, calibration.csv) after its header, as lists of strings."""
    with open(path, newline="") as f:
        return [row for row in csv.reader(f)][1:]


@pytest.fixture(scope="session")
def read_eval_csv():
    """read_eval_csv(path) -> (header, rows as lists of strings)."""

    def read(path):
        with open(path, newline="") as f:
            header, *rows = list(csv.reader(f))
        return header, [row for row in rows if row]

    return read


@pytest.fixture(scope="session")
def read_scalars():
    """read_scalars(run_dir) -> {tag: [(step, value), ...]} from the run's TensorBoard event files."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    def read(run_dir):
        acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})  # 0: keep every point
        acc.Reload()
        return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}

    return read


def expected_eval_steps(total_timesteps: int, eval_freq: int) -> list:
    """One evaluation every eval_freq steps, plus the last step when it is not a multiple."""
    steps = list(range(eval_freq, total_timesteps + 1, eval_freq))
    return steps if steps and steps[-1] == total_timesteps else steps + [total_timesteps]


@pytest.fixture(scope="session")
def eval_steps():
    return expected_eval_steps


class E2ERun:
    """One finished run: the script, its Args overrides, its folder, and the process (a command-line
    run, E2E_CLI) or train()'s result (a run in this process; proc is None)."""

    def __init__(self, name, env_id, args, proc, run_dir, result=None):
        self.name, self.env_id, self.args, self.proc, self.run_dir = name, env_id, args, proc, run_dir
        self.result = result
        self.module = load_algo(name)

    def __repr__(self):
        return f"E2ERun({self.name}, {self.env_id})"


@pytest.fixture(scope="session")
def e2e_runs(tmp_path_factory):
    """e2e_runs(name_or_module, env_id) -> E2ERun: the run of E2E_ENVS[env_id], made once per session."""
    cache = {}

    def get(name, env_id):
        name = _script_name(name)
        if (name, env_id) not in cache:
            output_dir = tmp_path_factory.mktemp(f"e2e_{name}_{env_id}")
            args = dict(tiny_for(name), env=env_id, **E2E_ENVS[env_id], output_dir=str(output_dir), run_name="fixed")
            if env_id in E2E_CLI:
                run_cli = _run_script if name == E2E_PROCESS else main_in_process
                proc, result = run_cli(name, cli_flags(**args)), None
            else:
                proc, result = None, train_in_process(load_algo(name), args)
            cache[name, env_id] = E2ERun(name, env_id, args, proc, output_dir / "fixed", result)
        return cache[name, env_id]

    return get


_E2E_PARAMS = [(name, env_id) for name in ALGOS for env_id in E2E_ENVS]


@pytest.fixture(scope="session", params=_E2E_PARAMS, ids=[f"{n}-{e}" for n, e in _E2E_PARAMS])
def e2e_run(request, e2e_runs):
    """Each (script, env) of ALGOS x E2E_ENVS in turn, as e2e_runs gives it."""
    return e2e_runs(*request.param)


@pytest.fixture(scope="session")
def risky_runs(tmp_path_factory):
    """sac_qr trained briefly on tasks.risky:RiskyChoice-v0 (1500 steps, seed 1), neutral and CVaR_0.25,
    the neutral one with 200 calibration rollouts at its one evaluation (its training is the same
    without them): {"root": folder, "neutral": run folder, "cvar": run folder}, trained once per session
    (under -n, once for all workers: made_once)."""
    def make(root):
        algo = load_algo("sac_qr")
        for risk, param, calibration in [("neutral", None, 200), ("cvar", 0.25, 0)]:
            train_in_process(algo, dict(tiny_for("sac_qr"), env="tasks.risky:RiskyChoice-v0", n_quantiles=7,
                                        total_timesteps=1500, learning_starts=300, batch_size=64, hidden_dim=32,
                                        eval_freq=1500, seed=1, output_dir=str(root), run_name=risk, risk=risk,
                                        risk_param=param, calibration_episodes=calibration))

    root = made_once(tmp_path_factory, "risky", make)
    return {"root": root, "neutral": root / "neutral", "cvar": root / "cvar"}


def made_once(tmp_path_factory, name: str, make) -> Path:
    """A folder that make(folder) fills, made once per test session: under pytest-xdist (-n) the workers
    share the session's base folder, and the first to take the lock makes it while the others wait,
    then read it (their tests only read it)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        folder = tmp_path_factory.mktemp(name)
        make(folder)
        return folder
    from filelock import FileLock

    shared = tmp_path_factory.getbasetemp().parent  # the same for every worker of this session
    folder, done = shared / name, shared / f"{name}.done"
    with FileLock(str(shared / f"{name}.lock")):
        if not done.exists():
            folder.mkdir()
            make(folder)
            done.touch()
    return folder


def train_in_process(module, args: dict) -> dict:
    """module.train(module.Args(**args)) in this process, with torch's thread count restored after it
    (TINY's threads=1 would otherwise hold for every later test)."""
    import torch

    threads = torch.get_num_threads()
    try:
        return module.train(module.Args(**args))
    finally:
        torch.set_num_threads(threads)


# ---------------------------------------------------------------------------------------------
# Runs stopped at a checkpoint, and checkpoints as a GPU run writes them
# ---------------------------------------------------------------------------------------------


class StopAfterCheckpoint(Exception):
    """Raised just after checkpoint.pt is written: the run dies there, as a preempted one does."""


def interrupted_run(module, args: dict, evaluations_after: int = 0):
    """train(args) in this process, stopped right after its first checkpoint, or after the
    `evaluations_after`-th evaluation (model.pt saved) that follows it, as a run preempted between
    checkpoints is; returns the run folder."""
    from utils import run

    save_atomic = run.save_atomic
    saved = []

    def save_then_stop(obj, path):
        save_atomic(obj, path)
        name = os.path.basename(path)
        if name == "checkpoint.pt" or (saved and name == "model.pt"):
            saved.append(name)
        if len(saved) == 1 + evaluations_after:
            raise StopAfterCheckpoint

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(run, "save_atomic", save_then_stop)
        with pytest.raises(StopAfterCheckpoint):
            train_in_process(module, args)
    return os.path.join(args["output_dir"], args["run_name"])


def tensors(obj, where="checkpoint"):
    """(path, tensor) for every tensor in a nest of dicts, lists and tuples."""
    import torch

    if isinstance(obj, torch.Tensor):
        yield where, obj
    elif isinstance(obj, dict):
        for key, value in obj.items():
            yield from tensors(value, f"{where}[{key!r}]")
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            yield from tensors(value, f"{where}[{i}]")


def save_as_from_cuda(obj, path):
    """torch.save with every storage tagged "cuda:0", as a GPU run's checkpoint is: loading it
    without a map_location needs that GPU."""
    import torch

    registry = torch.serialization._package_registry
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch.serialization, "_package_registry",
                   [(-1, lambda storage: "cuda:0", lambda storage, location: None), *registry])
        torch.save(obj, path)


# SLURM: a real single-node cluster on localhost (tests/test_benchmark.py, tests/test_tune.py)
START_SLURM = REPO_ROOT / "tests" / "slurm" / "start_slurm.sh"
SLURM_DIR = Path(os.environ.get("BENCH_SLURM_DIR", "/tmp/bench-slurm"))
SLURM_STARTED = SLURM_DIR.with_name(SLURM_DIR.name + ".started-by-pytest")  # the tests started it: they stop it


def slurm_env() -> dict:
    env = {**os.environ, "PATH": os.environ.get("PATH", "") + ":/usr/sbin"}
    local_conf = SLURM_DIR / "slurm.conf"
    if "SLURM_CONF" not in env and local_conf.exists():
        env["SLURM_CONF"] = str(local_conf)  # the cluster tests/slurm/start_slurm.sh started
    return env


def slurm_is_up(env) -> bool:
    try:
        return subprocess.run(["sinfo", "-h"], env=env, capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.fixture(scope="session")
def slurm():
    """The environment for SLURM's commands of a running cluster, started here if need be: once per
    test run (its start takes ~15 s), under a lock that the workers of -n share; what the tests
    started, pytest_sessionfinish stops once every worker has finished."""
    from filelock import FileLock

    if shutil.which("sbatch") is None:
        pytest.skip("SLURM is not installed (apt-get install slurm-wlm munge; tests/slurm/start_slurm.sh starts it)")
    with FileLock(str(SLURM_DIR.with_name(SLURM_DIR.name + ".lock"))):
        env = slurm_env()
        if not slurm_is_up(env):
            if os.geteuid() != 0:
                pytest.skip("no SLURM cluster is running, and starting one (tests/slurm/start_slurm.sh) needs root")
            proc = subprocess.run(["bash", str(START_SLURM)], capture_output=True, text=True, timeout=120)
            if proc.returncode != 0:
                pytest.skip(f"could not start SLURM with tests/slurm/start_slurm.sh: {proc.stderr.strip()}")
            SLURM_STARTED.touch()
            env = slurm_env()
            if not slurm_is_up(env):
                pytest.skip("tests/slurm/start_slurm.sh ran, but sinfo does not answer")
    return env


def pytest_sessionfinish(session):
    # in the process that runs pytest (under -n: the controller, after its workers), not in a worker
    if not os.environ.get("PYTEST_XDIST_WORKER") and SLURM_STARTED.exists():
        subprocess.run(["bash", str(START_SLURM), "--stop"], capture_output=True, timeout=60)
        SLURM_STARTED.unlink(missing_ok=True)
