"""The GPU check: one call of at most 8 minutes on an air-gapped GPU node (PyTorch with CUDA and the
usual scientific packages installed, nothing else), everything else from a folder of wheels.

    python bench/speed/gpu_check.py --wheels DIR [--out DIR]

Stages, in order, each a subprocess (the smoke runs a pool of them) under its own time limit, its
log kept in --out; each stage's lines are printed, and summary.txt rewritten, as soon as it ends, so
a stage that times out or crashes loses no line of the ones before it:

    setup  (20 s)   pip install --no-index --no-deps --target <a temporary site> DIR/*.whl, that site
                    first on PYTHONPATH; then the imports the scripts need: a missing one stops the
                    check at once with `error: cannot import X (...)`, exit status 2
    smoke  (180 s)  a 300-step run of each script, eager and compiled (12 runs, 6 at a time), on
                    Hopper-v5 at N = 25, the scripts' default widths, learning_starts 100, no
                    calibration, one evaluation (the last step); each prints one line: host-device
                    synchronisations per step and steps/s between steps 150 and 250, the CUDA graphs
                    captured (utils.compile.EVENTS), dynamo's graph breaks and graphs, any fallback
                    ("compiled-FALLBACK" / "compiled-UNCAPTURED": never shown as a compiled speed)
    tests  (90 s)   pytest: the resume, RNG and capturable tests of tests/test_resume_anywhere.py,
                    tests/test_gpu_path.py and tests/test_cuda_graphs.py (the CUDA ones skip without a GPU)
    speed  (120 s)  bench/speed/speed.py --modes "compiled eager" at N = 25 for td3_qr, sac_qr and sac_fqf
                    on Hopper-v5, calibration off (the smoke runs' configuration: inductor's cache is warm)
    peers  (60 s)   SB3 TD3 / SAC and sb3-contrib TQC (bench/speed/speed.py --peers) on the same GPU, in a
                    process of their own: a crash there loses no script row

On a machine without a GPU it runs end to end and says "no GPU: ..." for what needs one: the smoke
runs only eager (compiled CPU runs take minutes; --cpu-compiled runs them anyway), the CUDA tests
skip (pytest says so), speed and peers are skipped. Exit status: 0 every stage ran and passed, 1 a
stage failed or timed out, 2 a mistake in the flags or a failed setup (nothing else ran).

Output folder (at most 8 files): summary.txt, setup.log, smoke.log, tests.log, speed.log, speed.md,
speed.json, peers.log. --limit STAGE=SECONDS (or GPU_CHECK_LIMITS="smoke=60,tests=30") changes a
stage's time limit; --stages picks the stages after setup.

The wheel folder for such a node (Python 3.12, x86-64), 24 wheels, 26.3 MB (25.1 MiB) together,
fetched where pip can reach PyPI:

    python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \\
        --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \\
        -d /tmp/gpu_wheels gymnasium==1.4.0 farama-notifications==0.0.6 cloudpickle==3.1.3 \\
        typing_extensions==4.16.0 tyro==1.0.16 docstring-parser==0.18.0 typeguard==4.7.0 \\
        tensorboard==2.21.0 tensorboard-data-server==0.7.2 absl-py==2.5.1 grpcio==1.86.0 markdown==3.11.4 \\
        packaging==26.4 protobuf==7.37.0 werkzeug==3.1.9 markupsafe==3.0.4 tqdm==4.70.1 mujoco==3.8.1 \\
        etils==1.15.0 glfw==2.11.1 PyOpenGL==4.0.0 imageio==2.38.2 stable-baselines3==2.9.2 sb3-contrib==2.9.2

    grpcio-1.86.0 (cp312 manylinux2014)      7217 KB    tyro-1.0.16                       212 KB
    mujoco-3.8.1 (cp312 manylinux_2_28)      7151 KB    stable_baselines3-2.9.2           184 KB
    tensorboard-2.21.0                       5387 KB    etils-1.15.0                      173 KB
    pyopengl-4.0.0                           3022 KB    packaging-26.4                    137 KB
    gymnasium-1.4.0                           465 KB    absl_py-2.5.1                     134 KB
    protobuf-7.37.0 (abi3 manylinux2014)      352 KB    markdown-3.11.4                   117 KB
    imageio-2.38.2                            321 KB    sb3_contrib-2.9.2                  91 KB
    glfw-2.11.1 (manylinux_2_28)              243 KB    tqdm-4.70.1                        78 KB
    werkzeug-3.1.9                            223 KB    typing_extensions-4.16.0           45 KB
    typeguard-4.7.0                            37 KB    markupsafe-3.0.4 (cp312)           22 KB
    docstring_parser-0.18.0                    22 KB    cloudpickle-3.1.3                  22 KB
    farama_notifications-0.0.6                  3 KB    tensorboard_data_server-0.7.2       2 KB

What a run needs of them, found by running a script with each one blocked: gymnasium, tyro with
docstring-parser, tensorboard with absl-py and protobuf, tqdm, mujoco, glfw and imageio (gymnasium's
MuJoCo renderer imports both when a MuJoCo task is made); the rest are their declared dependencies
(grpcio, markdown and werkzeug are tensorboard's server's). SB3 needs pandas and matplotlib only
lazily. PyBullet (about 100 MB) is not in the list: the MuJoCo tasks need none of it.
"""

import argparse
import atexit
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
STAGES = {"setup": 20, "smoke": 180, "tests": 90, "speed": 120, "peers": 60}  # seconds: 470 together
BUDGET_S = 480  # the whole check, setup included: every stage's limit is cut to what is left of it
OUT_FILES = ["summary.txt", "setup.log", "smoke.log", "tests.log", "speed.log", "speed.md", "speed.json", "peers.log"]
ALGOS = ["td3_qr", "sac_qr", "td3_iqn", "sac_iqn", "td3_fqf", "sac_fqf"]
SPEED_ALGOS = ["td3_qr", "sac_qr", "sac_fqf"]
ENV, N = "Hopper-v5", 25
# The smoke runs: 300 steps, the first 100 random; synchronisations and steps/s counted between two steps
SMOKE_STEPS, LEARNING_STARTS, WINDOW = 300, 100, (150, 250)
# The speed runs (bench/speed/speed.py): updates from step 101, measured over steps 300 to 800
SPEED_FLAGS = ["--env", ENV, "--n-quantiles", str(N), "--learning-starts", str(LEARNING_STARTS), "--warmup", "200"]
GOAL = ("sac_qr (compiled)", 725.0)  # LeanRL's compiled SAC (an expected-value critic) on one H100
# The tests stage: pytest -k selections, two processes side by side. Not the sync-count tests (12 x 2
# runs, half compiled: minutes; the smoke runs count the synchronisations) nor the captured-equals-eager
# ones (four tiny configurations compiled cold: minutes)
TEST_FILES = ["tests/test_resume_anywhere.py", "tests/test_gpu_path.py", "tests/test_cuda_graphs.py"]
TEST_GROUPS = [("resume and RNG", TEST_FILES[:2], "resume or rng"),
               ("capturable (eager and compiled)", ["tests/test_cuda_graphs.py"], "capturable")]

# What the scripts (and bench/speed/speed.py) import, in an order where a missing dependency is named by
# itself: tyro before its users, glfw and imageio before gymnasium's MuJoCo renderer imports them.
REQUIRED = ["torch", "numpy", "gymnasium", "docstring_parser", "tyro", "tqdm", "absl", "google.protobuf",
            "tensorboard", "torch.utils.tensorboard", "tensorboard.backend.event_processing.event_accumulator",
            "mujoco", "glfw", "imageio", "gymnasium.envs.mujoco.mujoco_rendering"]
OPTIONAL = ["pytest", "stable_baselines3", "sb3_contrib"]  # the tests stage; the peers
IMPORT_CHECK = r"""
import importlib, json, os, sys, time
start = time.time()
def why(e):
    text = str(e).strip().splitlines()
    return type(e).__name__ + (": " + text[0][:200] if text else "")
for name in sys.argv[1].split(","):
    try:
        importlib.import_module(name)
    except BaseException as e:  # ImportError, or whatever a broken package raises on import
        print("IMPORT_FAILED " + json.dumps([name, why(e)]), flush=True)
        sys.exit(3)
optional = {}
for name in sys.argv[2].split(","):
    try:
        importlib.import_module(name)
        optional[name] = ""
    except BaseException as e:
        optional[name] = why(e)
import gymnasium as gym, torch
try:
    env = gym.make(sys.argv[3])
    env.reset(seed=0)
    env.close()
except BaseException as e:
    print("IMPORT_FAILED " + json.dumps([sys.argv[3] + " (gym.make)", why(e)]), flush=True)
    sys.exit(3)
cuda = torch.cuda.is_available()
versions = {m: getattr(sys.modules[m], "__version__", "?") for m in ("torch", "numpy", "gymnasium", "tyro", "mujoco", "tensorboard")}
print("SETUP " + json.dumps(dict(cuda=cuda, device=torch.cuda.get_device_name() if cuda else None,
                                 cuda_version=torch.version.cuda, python=sys.version.split()[0], cores=os.cpu_count(),
                                 versions=versions, optional=optional, import_s=round(time.time() - start, 1))), flush=True)
"""


# ---------------------------------------------------------------------------------------------
# Running a stage: a subprocess in its own session, killed with all its children at the limit
# ---------------------------------------------------------------------------------------------


def start(cmd, log, env):
    log.write("$ " + shlex.join(["<the import check of bench/speed/gpu_check.py>" if arg == IMPORT_CHECK else arg for arg in cmd]) + "\n")
    log.flush()
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env, start_new_session=True)


def kill(proc):
    """proc and every process it started (its session's group: compile workers, pytest's runs)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def run_logged(cmd, log_path, limit, env, mode="w"):
    """cmd under a time limit, its output into log_path -> (returncode, or None when it timed out; seconds; output)."""
    started = time.time()
    with open(log_path, mode) as log:
        proc = start(cmd, log, env)
        try:
            rc = proc.wait(timeout=max(limit, 0.1))
        except subprocess.TimeoutExpired:
            kill(proc)
            rc = None
            log.write(f"\n[gpu_check: killed after {limit:.0f} s, the stage's time limit]\n")
    with open(log_path, errors="replace") as f:
        return rc, time.time() - started, f.read()


class Summary:
    """The check's lines: printed as they come, summary.txt rewritten with each."""

    def __init__(self, out: Path):
        self.path, self.lines, self.failed = out / "summary.txt", [], False

    def add(self, *lines, failed=False):
        self.failed |= failed
        for line in lines:
            print(line, flush=True)
            self.lines.append(line)
        self.path.write_text("\n".join(self.lines) + "\n")

    def error(self, line):
        """A failed setup: one `error:` line (stderr, and summary.txt), exit status 2; nothing else runs."""
        print(line, file=sys.stderr, flush=True)
        self.lines.append(line)
        self.path.write_text("\n".join(self.lines) + "\n")
        sys.exit(2)


# ---------------------------------------------------------------------------------------------
# The smoke runs' worker: one script's train() in this process, counting and timing between two steps
# ---------------------------------------------------------------------------------------------


def worker(algo: str, mode: str, run_dir: str, threads: int):
    import importlib.util
    import warnings

    sys.path.insert(0, str(ROOT / "algos"))
    import torch
    from torch._dynamo.utils import counters

    from utils import compile as compiling
    from utils import run as run_module

    spec = importlib.util.spec_from_file_location(algo, ROOT / "algos" / f"{algo}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[algo] = module  # dataclasses look their module up here
    spec.loader.exec_module(module)

    cuda = torch.cuda.is_available()
    first, last = WINDOW
    state = dict(syncs=0, counting=False, started=time.perf_counter())
    shown = warnings.showwarning

    def count_syncs(message, category, *rest, **kwargs):  # torch's sync debug mode warns at each synchronisation
        if "synchroniz" in str(message):
            state["syncs"] += state["counting"]
        else:
            shown(message, category, *rest, **kwargs)

    warnings.filterwarnings("always", message=".*synchroniz")
    warnings.showwarning = count_syncs
    end_step = run_module.Run.end_step

    def timed_end_step(self, step):
        end_step(self, step)
        if step == first:  # the synchronisation and the clock outside the counted window
            if cuda:
                torch.cuda.synchronize()
            state["t0"] = time.perf_counter()
            if cuda:
                torch.cuda.set_sync_debug_mode("warn")
            state["counting"] = True
        elif step == last:
            state["counting"] = False
            if cuda:
                torch.cuda.set_sync_debug_mode("default")
                torch.cuda.synchronize()
            state["t1"] = time.perf_counter()

    run_module.Run.end_step = timed_end_step
    args = module.Args(env=ENV, n_quantiles=N, total_timesteps=SMOKE_STEPS, learning_starts=LEARNING_STARTS,
                       eval_freq=10**6, eval_episodes=1, calibration_episodes=0, compile=mode == "compiled",
                       progress=False, threads=threads, output_dir=run_dir, run_name=f"{algo}-{mode}")
    result = module.train(args)
    events = list(compiling.EVENTS)
    print("GPU_CHECK_SMOKE " + json.dumps(dict(
        algo=algo, mode=mode, cuda=cuda, syncs_per_step=state["syncs"] / (last - first) if cuda else None,
        sps=(last - first) / (state["t1"] - state["t0"]), warmup_s=state["t0"] - state["started"],
        compiled=[e.split(" ", 1)[1] for e in events if e.startswith("compiled ")],
        captured=[e.split(" ", 1)[1] for e in events if e.startswith("captured ")],
        fallbacks=[e for e in events if e.startswith("fallback")],
        graph_breaks=sum(counters["graph_break"].values()), graphs=counters["stats"]["unique_graphs"],
        final_return=result["final_mean_return"])), flush=True)


def smoke_line(algo, mode, result, log_text, rc, seconds, limit):
    """One run's line: its mode, marked where compiling fell back or a graph was not captured."""
    if rc is None:
        return f"  {algo:8} {mode:9} TIMEOUT: killed after {seconds:.0f} s (the stage's {limit:.0f} s); its log in smoke.log", True
    if rc != 0 or result is None:
        last = [line for line in log_text.splitlines() if line.strip()][-1:] or ["no output"]
        return f"  {algo:8} {mode:9} FAILED (exit {rc}, {seconds:.0f} s): {last[0][:160]}", True
    label, problems, missing = mode, [], []
    if mode == "compiled":
        if result["fallbacks"] or "--compile failed" in log_text:
            problems.append("FALLBACK")
        missing = [fn for fn in result["compiled"] if fn not in result["captured"]]
        if result["cuda"] and missing:
            problems.append("UNCAPTURED")
        label = "-".join(["compiled"] + problems)
    syncs = "n/a (CPU)" if result["syncs_per_step"] is None else f"{result['syncs_per_step']:.2f}"
    line = (f"  {algo:8} {label:9} syncs/step {syncs}  steps/s {result['sps']:7.1f}"
            + (" (not a compiled speed)" if problems else "")
            + "  CUDA graphs " + (f"{len(result['captured'])}/{len(result['compiled'])}" if result["cuda"] else "-")
            + f"  dynamo graphs {result['graphs']}, breaks {result['graph_breaks']}"
            + f"  first {WINDOW[0]} steps {result['warmup_s']:.0f} s  run {seconds:.0f} s")
    if problems:
        line += "  [" + "; ".join(result["fallbacks"] + [f"not captured: {fn}" for fn in missing
                                                         if "UNCAPTURED" in problems]) + "]"
    return line, bool(problems)


def stage_smoke(summary, limit, env, gpu, opts, out, cores):
    modes = ["compiled", "eager"] if gpu or opts.cpu_compiled else ["eager"]
    algos = opts.algos.split()
    parallel = opts.parallel or max(1, min(6 if gpu else 2, cores))
    threads = 0 if gpu else max(1, cores // parallel)  # on the CPU the runs share the cores
    # the compiled runs first (the longest: compiling), FQF's first among them
    jobs = [(algo, mode) for mode in modes for algo in reversed(algos)]
    tmp = Path(tempfile.mkdtemp(prefix="gpu_check_smoke_"))
    deadline, running, done = time.time() + limit, {}, {}
    started = time.time()
    try:
        while jobs or running:
            while jobs and len(running) < parallel:
                algo, mode = jobs.pop(0)
                log = open(tmp / f"{algo}-{mode}.log", "w")
                cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", algo, "--worker-mode", mode,
                       "--worker-dir", str(tmp / "runs"), "--worker-threads", str(threads)]
                running[(algo, mode)] = (start(cmd, log, env), log, time.time())
            time.sleep(0.2)
            for key, (proc, log, t0) in list(running.items()):
                if proc.poll() is not None:
                    done[key] = (proc.returncode, time.time() - t0)
                    log.close()
                    del running[key]
            if time.time() > deadline:
                for key, (proc, log, t0) in running.items():
                    kill(proc)
                    log.close()
                    done[key] = (None, time.time() - t0)
                running = {}
                break
        lines, failed = [], False
        with open(out / "smoke.log", "w") as smoke_log:
            for algo in algos:
                for mode in ["eager", "compiled"]:
                    if (algo, mode) not in done:
                        if mode in modes:
                            lines.append(f"  {algo:8} {mode:9} NOT RUN: the stage's {limit:.0f} s ran out first")
                            failed = True
                        continue
                    rc, seconds = done[(algo, mode)]
                    text = (tmp / f"{algo}-{mode}.log").read_text(errors="replace")
                    smoke_log.write(f"===== {algo} {mode}: exit {rc}, {seconds:.1f} s\n{text}\n")
                    found = [json.loads(line.split(" ", 1)[1]) for line in text.splitlines()
                             if line.startswith("GPU_CHECK_SMOKE ")]
                    line, bad = smoke_line(algo, mode, found[-1] if found else None, text, rc, seconds, limit)
                    lines.append(line)
                    failed |= bad
        head = (f"smoke: {len(done)} run{'s' * (len(done) != 1)} of {SMOKE_STEPS} steps on {ENV}, N = {N}, {parallel} at a time, "
                f"in {time.time() - started:.0f} s (limit {limit:.0f} s); syncs and steps/s between steps "
                f"{WINDOW[0]} and {WINDOW[1]} (runs side by side: bench/speed/speed.py's are the speeds to quote)")
        tail = [] if "compiled" in modes else [
            "  compiled: no GPU: not run (compiling the six scripts' updates on a CPU takes minutes: on a 2-core one "
            "35 s for td3_qr to 65 s for sac_fqf, each; --cpu-compiled runs them anyway; tests/test_compiled_update.py "
            "checks them)"]
        summary.add(head, *lines, *tail, failed=failed)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# The other stages
# ---------------------------------------------------------------------------------------------


def pytest_report(name, rc, seconds, limit, text):
    """One pytest process's line (and its failures) from its -v -rs output, also when it was killed."""
    results = re.findall(r"^(tests/\S+) (PASSED|FAILED|SKIPPED|ERROR|XFAIL|XPASS)", text, re.M)
    counts = {}
    for _, result in results:
        counts[result] = counts.get(result, 0) + 1
    told = ", ".join(f"{v} {k.lower()}" for k, v in counts.items()) or "none finished"
    if rc is None:
        running = re.findall(r"^(tests/\S+::\S+) *$", text, re.M)
        return [f"  {name}: TIMEOUT after {seconds:.0f} s (limit {limit:.0f} s): {told}"
                + (f"; running then: {running[-1]}" if running else "") + "; tests.log has the rest"], True
    final = re.findall(r"^=+ (.*(?:passed|failed|skipped|error|deselected|no tests ran).*) =+$", text, re.M)
    failures = [f"    FAILED {test}" for test, result in results if result in ("FAILED", "ERROR")]
    return [f"  {name}: {final[-1] if final else told} (exit {rc}, {seconds:.0f} s)", *failures], rc != 0


def stage_tests(summary, limit, env, gpu, setup):
    if setup["optional"].get("pytest"):
        summary.add(f"tests: pytest is not installed ({setup['optional']['pytest']}): skipped", failed=True)
        return
    out, started = summary.path.parent, time.time()
    tmp = Path(tempfile.mkdtemp(prefix="gpu_check_tests_"))
    procs = []
    try:  # the groups side by side (one compiles: CPU work), each under the stage's limit
        for i, (name, files, k) in enumerate(TEST_GROUPS):
            cmd = [sys.executable, "-m", "pytest", "-v", "-rs", "-p", "no:cacheprovider", *files, "-k", k]
            log = open(tmp / f"{i}.log", "w")
            procs.append((name, start(cmd, log, env), log))
        ended = {}  # i -> (returncode, or None when killed at the limit; seconds)
        while len(ended) < len(procs):
            time.sleep(0.2)
            for i, (name, proc, log) in enumerate(procs):
                if i not in ended and proc.poll() is not None:
                    ended[i] = (proc.returncode, time.time() - started)
            if time.time() > started + limit:
                for i, (name, proc, log) in enumerate(procs):
                    if i not in ended:
                        kill(proc)
                        log.write(f"\n[gpu_check: killed after {limit:.0f} s, the stage's time limit]\n")
                        ended[i] = (None, time.time() - started)
        lines, failed, skips = [], False, set()
        with open(out / "tests.log", "w") as tests_log:
            for i, (name, proc, log) in enumerate(procs):
                log.close()
                rc, seconds = ended[i]
                text = (tmp / f"{i}.log").read_text(errors="replace")
                tests_log.write(f"===== {name}\n{text}\n")
                group_lines, bad = pytest_report(name, rc, seconds, limit, text)
                lines += group_lines
                failed |= bad
                skips |= set(re.findall(r"^SKIPPED \[\d+\] \S+: (.*)$", text, re.M))
    finally:
        for _, proc, log in procs:
            if proc.poll() is None:
                kill(proc)
            log.close()
        shutil.rmtree(tmp, ignore_errors=True)
    summary.add(f"tests: {len(TEST_GROUPS)} pytest processes side by side in {time.time() - started:.0f} s "
                f"(limit {limit:.0f} s)", *lines, *[f"  skipped: {reason}" for reason in sorted(skips)],
                *([] if gpu else ["  no GPU: the CUDA tests skip here" + (" (the reason above)" if skips else "")
                                  + "; on a GPU they run"]),
                failed=failed)


def speed_rows(text):
    """bench/speed/speed.py's progress lines: `label N=25: 712.3 steps/s (note)` -> [(label, sps, note)]."""
    rows = re.findall(r"^(\S+(?: \((?:compiled|eager)\))?) N=\d+: (\S+) steps/s(?: \((.*)\))?$", text, re.M)
    return [(label, float(sps), note) for label, sps, note in rows]


def stage_speed(summary, limit, env, gpu, out, measure):
    if not gpu:
        summary.add("speed: no GPU: skipped (bench/speed/speed.py --modes \"compiled eager\" times the scripts on a CPU; "
                    "docs/speed.md has this machine's table)")
        return
    cmd = [sys.executable, "bench/speed/speed.py", *SPEED_FLAGS, "--measure", str(measure), "--algos", " ".join(SPEED_ALGOS),
           "--modes", "compiled eager", "--output", str(out / "speed.md")]
    rc, seconds, text = run_logged(cmd, out / "speed.log", limit, env)
    rows = {label: (sps, note) for label, sps, note in speed_rows(text)}
    state = "TIMEOUT" if rc is None else f"exit {rc}"
    lines = [f"speed: bench/speed/speed.py on {ENV}, N = {N}, steps/s over steps {LEARNING_STARTS + 200} to "
             f"{LEARNING_STARTS + 200 + measure}, one run at a time ({state}, {seconds:.0f} s, limit {limit:.0f} s)"]
    for algo in SPEED_ALGOS:
        cells = []
        for mode in ("compiled", "eager"):
            sps, note = rows.get(f"{algo} ({mode})", (None, ""))
            cells.append(f"{mode} " + ("not timed" if sps is None else f"{sps:7.1f}" + (f" ({note})" if note else "")))
        lines.append(f"  {algo:8} " + "   ".join(cells))
    goal_label, goal = GOAL
    if goal_label in rows and not rows[goal_label][1]:
        sps = rows[goal_label][0]
        lines.append(f"  goal: {goal_label} >= {goal:.0f} steps/s (LeanRL's compiled SAC on one H100): "
                     f"{sps:.1f}, {'met' if sps >= goal else 'not met'}")
    bad = rc != 0 or any(note for _, note in rows.values()) or len(rows) < 2 * len(SPEED_ALGOS)
    summary.add(*lines, failed=bad)


def stage_peers(summary, limit, env, gpu, setup, out, measure):
    if not gpu:
        summary.add("peers: no GPU: skipped (bench/speed/speed.py --peers times SB3 on a CPU)")
        return
    missing = {k: v for k, v in setup["optional"].items() if k in ("stable_baselines3", "sb3_contrib") and v}
    if missing:
        summary.add(f"peers: stable-baselines3 / sb3-contrib not installed ({'; '.join(missing.values())}): skipped "
                    "(their wheels: stable_baselines3-2.9.2 and sb3_contrib-2.9.2, see this script's docstring)")
        return
    cmd = [sys.executable, "bench/speed/speed.py", *SPEED_FLAGS, "--algos", "", "--peers", "--peer-measure", str(measure)]
    rc, seconds, text = run_logged(cmd, out / "peers.log", limit, env)
    rows = re.findall(r"^(sb3_td3|sb3_sac|tqc N=\d+): (\S+) steps/s$", text, re.M)
    state = "TIMEOUT" if rc is None else f"exit {rc}"
    summary.add(f"peers: on the same GPU, {measure} steps measured ({state}, {seconds:.0f} s, limit {limit:.0f} s): "
                + (", ".join(f"{name} {float(sps):.1f}" for name, sps in rows) or "none timed; peers.log says why"),
                failed=rc != 0)


def stage_setup(summary, limit, env, wheels, out):
    """pip install of the wheels, then the import check -> the machine's facts (dict); exits 2 on failure."""
    started = time.time()
    log_path = out / "setup.log"
    log_mode = "w"
    if wheels:
        site = tempfile.mkdtemp(prefix="gpu_check_site_")
        atexit.register(shutil.rmtree, site, ignore_errors=True)
        cmd = [sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--no-cache-dir",
               "--disable-pip-version-check", "--target", site, *sorted(str(p) for p in wheels)]
        rc, seconds, text = run_logged(cmd, log_path, limit, env)
        if rc != 0:
            last = [line for line in text.splitlines() if line.strip() and not line.startswith("$ ")][-1:] or ["timed out"]
            summary.error(f"error: pip install of the {len(wheels)} wheels failed "
                          f"({'timed out' if rc is None else f'exit {rc}'}: {last[0][:200]}); setup.log has the rest")
        env["PYTHONPATH"] = os.pathsep.join([site] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        log_mode = "a"
    cmd = [sys.executable, "-c", IMPORT_CHECK, ",".join(REQUIRED), ",".join(OPTIONAL), ENV]
    rc, seconds, text = run_logged(cmd, log_path, limit - (time.time() - started), env, mode=log_mode)
    failed = re.findall(r"^IMPORT_FAILED (.*)$", text, re.M)
    if failed:
        name, why = json.loads(failed[-1])
        verb = "make" if name.endswith("(gym.make)") else "import"
        summary.error(f"error: cannot {verb} {name.replace(' (gym.make)', '')} ({why})"
                      + ("; with --wheels, add its wheel (bench/speed/gpu_check.py's docstring lists them)" if verb == "import" else ""))
    facts = re.findall(r"^SETUP (.*)$", text, re.M)
    if rc != 0 or not facts:
        last = [line for line in text.splitlines() if line.strip()][-1:] or ["no output"]
        summary.error(f"error: the import check {'timed out' if rc is None else f'failed (exit {rc})'}: {last[0][:200]}")
    setup = json.loads(facts[-1])
    smi = shutil.which("nvidia-smi")
    if smi:
        run_logged([smi, "-L"], log_path, 5, env, mode="a")
    v = setup["versions"]
    where = f"GPU {setup['device']} (CUDA {setup['cuda_version']})" if setup["cuda"] else "no GPU: torch.cuda.is_available() is False"
    optional = ", ".join(f"{k} {'yes' if not why else 'no'}" for k, why in setup["optional"].items())
    summary.add(f"setup: {where}; Python {setup['python']}, {setup['cores']} cores; torch {v['torch']}, numpy {v['numpy']}, "
                f"gymnasium {v['gymnasium']}, tyro {v['tyro']}, mujoco {v['mujoco']}, tensorboard {v['tensorboard']}; "
                f"{optional}; " + (f"{len(wheels)} wheels installed, " if wheels else "no --wheels, ")
                + f"imports {setup['import_s']:.0f} s, stage {time.time() - started:.0f} s")
    return setup


# ---------------------------------------------------------------------------------------------


def usage_error(message):
    """A mistake in the flags: one `error:` line, exit status 2, before anything runs."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def parse_limits(items):
    limits = dict(STAGES)
    for item in items:
        name, _, value = item.partition("=")
        if name not in STAGES:
            usage_error(f"--limit / GPU_CHECK_LIMITS: unknown stage {name!r} (stages: {', '.join(STAGES)})")
        try:
            limits[name] = float(value)
        except ValueError:
            usage_error(f"--limit / GPU_CHECK_LIMITS: {item!r} is not STAGE=SECONDS")
    return limits


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--wheels", help="folder of wheels to install first (pip install --no-index --no-deps --target)")
    p.add_argument("--out", default=os.path.join(tempfile.gettempdir(), "gpu_check"), help="output folder (default: %(default)s)")
    p.add_argument("--stages", default="smoke tests speed peers", help="the stages after setup (default: %(default)s)")
    p.add_argument("--limit", action="append", default=[], metavar="STAGE=SECONDS", help="a stage's time limit")
    p.add_argument("--algos", default=" ".join(ALGOS), help="the smoke runs' scripts (default: all six)")
    p.add_argument("--parallel", type=int, default=0, help="smoke runs at a time (default: 6 on a GPU, 2 on a CPU)")
    p.add_argument("--measure", type=int, default=500, help="steps the speed stage measures (a multiple of 100)")
    p.add_argument("--peer-measure", type=int, default=300, help="steps the peers stage measures")
    p.add_argument("--cpu-compiled", action="store_true", help="without a GPU, also the compiled smoke runs (minutes)")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--worker-mode", help=argparse.SUPPRESS)
    p.add_argument("--worker-dir", help=argparse.SUPPRESS)
    p.add_argument("--worker-threads", type=int, default=0, help=argparse.SUPPRESS)
    opts = p.parse_args()
    if opts.worker:
        return worker(opts.worker, opts.worker_mode, opts.worker_dir, opts.worker_threads)

    env_limits = [item for item in os.environ.get("GPU_CHECK_LIMITS", "").replace(",", " ").split() if item]
    limits = parse_limits(env_limits + opts.limit)
    stages = opts.stages.split()
    unknown = [s for s in stages if s not in STAGES or s == "setup"]
    if unknown:
        usage_error(f"--stages: unknown stage(s) {' '.join(unknown)} (after setup: smoke tests speed peers)")
    if any(a not in ALGOS for a in opts.algos.split()):
        usage_error(f"--algos: the scripts are {' '.join(ALGOS)}")
    if opts.measure % 100 or opts.measure <= 0:
        usage_error("--measure must be a positive multiple of 100 (the scripts log steps/s every 100 steps)")
    wheels = []
    if opts.wheels is not None:
        if not os.path.isdir(opts.wheels):
            usage_error(f"--wheels: no such folder: {opts.wheels}")
        wheels = sorted(Path(opts.wheels).glob("*.whl"))
        if not wheels:
            usage_error(f"--wheels: {opts.wheels} holds no .whl file")
    out = Path(opts.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        for name in OUT_FILES:  # a folder used before: no stale file of an earlier check
            (out / name).unlink(missing_ok=True)
    except OSError as e:
        usage_error(f"--out: cannot write {opts.out}: {e.strerror}")

    started = time.time()
    deadline = started + BUDGET_S
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    summary = Summary(out)
    summary.add(f"gpu_check: stages setup {' '.join(stages)}; limits " + ", ".join(
        f"{s} {limits[s]:.0f} s" for s in ["setup", *stages]) + f"; at most {BUDGET_S} s in all; logs in {out}")

    def limit_of(stage):
        return min(limits[stage], deadline - time.time() - 2)

    setup = stage_setup(summary, limit_of("setup"), env, wheels, out)
    gpu, cores = setup["cuda"], setup["cores"] or 1
    for stage in stages:
        limit = limit_of(stage)
        if limit < min(limits[stage], 5):  # what is left of the check's time is less than the stage needs
            summary.add(f"{stage}: skipped: the check's {BUDGET_S} s are spent", failed=True)
            continue
        t0 = time.time()
        try:
            if stage == "smoke":
                stage_smoke(summary, limit, env, gpu, opts, out, cores)
            elif stage == "tests":
                stage_tests(summary, limit, env, gpu, setup)
            elif stage == "speed":
                stage_speed(summary, limit, env, gpu, out, opts.measure)
            elif stage == "peers":
                stage_peers(summary, limit, env, gpu, setup, out, opts.peer_measure)
        except Exception as e:  # a bug of this script: the next stages still run
            summary.add(f"{stage}: CRASHED in gpu_check after {time.time() - t0:.0f} s: {type(e).__name__}: {e}", failed=True)
    files = sorted(f.name for f in out.iterdir() if f.is_file())
    summary.add(f"gpu_check: {'FAILED' if summary.failed else 'done'} in {time.time() - started:.0f} s; "
                f"{len(files)} files in {out}: {' '.join(files)}")
    sys.exit(1 if summary.failed else 0)


if __name__ == "__main__":
    main()
