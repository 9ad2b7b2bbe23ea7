"""Tests of benchmark.sh --tune (bench/tuning/tune.py, bench/tuning/report.py): optuna studies whose trials are
runs of a script.

Where the test is about the tuner's bookkeeping (pruning, retries, SLURM, bad input), the trials are
runs of tests/tune_fake/fake.py, a stand-in script whose returns are known in advance (no torch, a
fraction of a second a trial), so that which trial the median pruner stops is certain. The interrupted
study runs the real sac_qr on Pendulum-v1: its trials resume from the script's own checkpoint.pt.
"""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import load_bench
from tests.test_benchmark import BENCHMARK, TIMEOUT_S, benchmark, read_csv_rows as read_rows, requeue_task_0_and_wait

optuna = pytest.importorskip("optuna")
from optuna.trial import TrialState  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
FAKE = ["--algos", "fake", "--algos-dir", str(REPO_ROOT / "tests" / "tune_fake"), "--envs", "Fake-v0",
        "--n-quantiles", "7", "--total-timesteps", "1000", "--eval-freq", "100"]
STUDY = "Fake-v0__fake__N7"
# sac_qr in seconds: 800 steps of Pendulum-v1, small networks, a checkpoint at every evaluation
REAL = ["--algos", "sac_qr", "--envs", "Pendulum-v1", "--n-quantiles", "5", "--total-timesteps", "800",
        "--eval-freq", "200", "--eval-episodes", "1", "--", "--hidden-dim", "32", "--batch-size", "32",
        "--learning-starts", "100", "--no-compile", "--calibration-episodes", "0", "--checkpoint-freq", "200"]


def tune(*args, **kwargs) -> subprocess.CompletedProcess:
    return benchmark("--tune", *args, **kwargs)


def trials_of(storage: str, name: str = STUDY) -> list:
    """The trials of a study; storage as --storage takes it (journal:FILE too)."""
    storage = load_bench("tuning.tune").open_storage(storage)
    return optuna.load_study(study_name=name, storage=storage).get_trials(deepcopy=False)


def count(trials, *states) -> int:
    return sum(t.state in states for t in trials)


def test_a_study_prunes_and_writes_its_tables_and_figures(tmp_path):
    out = tmp_path / "tune"
    # two GPUs named: each of the two workers runs its trials on one of them, as the sweep spreads runs
    proc = tune(*FAKE, "--trials", 9, "--jobs", 2, "--output-dir", out, "--", "--delay", 0.2,
                env={"CUDA_VISIBLE_DEVICES": "0,1"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    trials = trials_of(f"sqlite:///{out}/tune.db")
    assert count(trials, TrialState.COMPLETE, TrialState.PRUNED) == 9 and len(trials) == 9
    # trial 8 scores -1000 (fake.py) and starts when at least 5 trials have completed: pruned at the
    # first evaluation after the warm-up (a third of 1000 steps), its process stopped there
    pruned = {t.number: t for t in trials if t.state == TrialState.PRUNED}
    assert 8 in pruned, [(t.number, t.state) for t in trials]
    folder = out / STUDY / "trial_0008"
    record = json.loads((folder / "pruned.json").read_text())
    assert record["step"] == 400 and record["score"] == -1000.0
    assert not (folder / "summary.json").exists()
    assert max(int(row["step"]) for row in read_rows(folder / "eval.csv")) < 1000
    gpu_of_worker = {}
    for t in trials:
        config = json.loads((out / STUDY / f"trial_{t.number:04d}" / "config.json").read_text())
        assert config["learning_rate"] == t.params["learning_rate"] and config["seed"] == 1
        gpu_of_worker.setdefault(t.user_attrs["worker"], set()).add(config["cuda_visible_devices"])
    assert sorted(map(sorted, gpu_of_worker.values())) == [["0"], ["1"]]
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    for t in complete:  # the score: the mean of the last 5 evaluations
        rows = read_rows(out / STUDY / f"trial_{t.number:04d}" / "eval.csv")
        assert t.value == pytest.approx(sum(float(r["mean_return"]) for r in rows[-5:]) / 5)

    rows = read_rows(out / STUDY / "tune.csv")
    assert [int(r["number"]) for r in rows] == list(range(9))
    assert {r["state"] for r in rows} == {"complete", "pruned"} and rows[8]["steps"] == "400"
    for name in ["tune.md", "history.png", "intermediate.png", "slice.png"]:
        assert (out / STUDY / name).stat().st_size > 0, name
    assert not (out / STUDY / "importances.png").exists()  # one parameter: no importances
    best = max(complete, key=lambda t: t.value)
    summary = read_rows(out / "tune.csv")
    assert len(summary) == 1 and summary[0]["parameter"] == "learning_rate" and summary[0]["default"] == "0.001"
    assert float(summary[0]["best"]) == best.params["learning_rate"]
    assert float(summary[0]["best_over_default"]) == pytest.approx(best.params["learning_rate"] / 1e-3)
    assert f"`--learning-rate {best.params['learning_rate']:.3g}`" in (out / "tune.md").read_text()

    # the same command again: the study has its 9 trials, nothing runs
    again = tune(*FAKE, "--trials", 9, "--jobs", 2, "--output-dir", out, "--", "--delay", 0.2)
    assert again.returncode == 0 and "started" not in again.stdout, again.stdout + again.stderr
    assert len(trials_of(f"sqlite:///{out}/tune.db")) == 9


def test_two_parameters_give_importances_and_the_shared_set(tmp_path):
    space = tmp_path / "space.yaml"
    space.write_text("learning_rate: {distribution: log_uniform, low: 1.0e-4, high: 1.0e-2}\n"
                     "hidden-dim: {distribution: int, low: 16, high: 64}\n")
    out = tmp_path / "tune"
    proc = tune(*FAKE, "--trials", 6, "--jobs", 1, "--search-space", space, "--output-dir", out, "--", "--delay", 0)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    trials = trials_of(f"sqlite:///{out}/tune.db")
    assert all(16 <= t.params["hidden_dim"] <= 64 for t in trials)
    assert (out / STUDY / "importances.png").exists()
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    best = max(complete, key=lambda t: t.value)
    # one study: the shared hidden_dim is its best's (the median of one)
    assert f"hidden_dim {best.params['hidden_dim']}" in (out / "tune.md").read_text()


def test_an_interrupted_study_of_the_real_script_continues_where_it_stopped(tmp_path):
    out = tmp_path / "tune"
    args = ["--trials", 2, "--jobs", 1, "--threads", 1, "--output-dir", out, *REAL]
    proc = subprocess.Popen(["bash", str(BENCHMARK), "--tune", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHON": sys.executable})
    study = out / "Pendulum-v1__sac_qr__N5"
    deadline = time.time() + TIMEOUT_S
    # Ctrl-C once a trial has finished and the next has a checkpoint to resume from (one at a time:
    # two workers sharing one study are tested below: the SLURM array and the SQLite pick)
    storage = f"sqlite:///{out}/tune.db"

    def complete_and_checkpointed():
        # trial 1's first checkpoint is far from its end (200 of 800 steps): it stops before finishing
        trials = trials_of(storage, study.name) if (out / "tune.json").exists() else []
        return count(trials, TrialState.COMPLETE) >= 1 and (study / "trial_0001" / "checkpoint.pt").exists()

    while not complete_and_checkpointed():
        assert time.time() < deadline and proc.poll() is None, proc.stdout.read() if proc.poll() is not None else ""
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    output = proc.communicate(timeout=TIMEOUT_S)[0]
    assert proc.returncode == 130, output
    assert "queued to resume" in output and "run the same command again" in output
    before = trials_of(storage, study.name)
    finished = {t.user_attrs["folder"] for t in before if t.state == TrialState.COMPLETE}
    waiting = [t for t in before if t.state == TrialState.WAITING]
    assert finished and waiting and count(before, TrialState.RUNNING) == 0
    for t in waiting:  # queued with the interrupted trial's parameters and folder
        old = before[t.user_attrs["retry_of"]]
        assert old.state == TrialState.FAIL and t.user_attrs["folder"] == old.user_attrs["folder"]
        assert t.system_attrs["fixed_params"] == old.params  # a queued trial's parameters, until asked

    checkpointed = {t.user_attrs["folder"] for t in waiting if (study / t.user_attrs["folder"] / "checkpoint.pt").exists()}
    assert checkpointed

    again = tune(*args)
    assert again.returncode == 0, again.stdout + again.stderr
    after = trials_of(storage, study.name)
    assert count(after, TrialState.COMPLETE, TrialState.PRUNED) == 2
    for t in waiting:  # each ran again in its folder, from its checkpoint if it had one
        retry = next(r for r in after if r.number == t.number)
        assert retry.state in (TrialState.COMPLETE, TrialState.PRUNED)
        assert retry.params == before[t.user_attrs["retry_of"]].params
        log = (study / t.user_attrs["folder"] / "run.log").read_text()
        assert ("resume from checkpoint.pt" in log) == (t.user_attrs["folder"] in checkpointed)
    for folder in finished:  # a finished trial never ran again
        assert (study / folder / "run.log").read_text().count("=== ") == 2  # its start, its exit
    for t in after:
        if t.state == TrialState.COMPLETE:
            assert t.user_attrs["steps"] == 800
            assert json.loads((study / t.user_attrs["folder"] / "config.json").read_text())["learning_rate"] == \
                t.params["learning_rate"]
    assert (study / "tune.md").exists() and (out / "tune.md").exists()


def test_under_sqlite_one_worker_at_a_time_picks_its_trial(tmp_path):
    """SQLite ignores optuna's row lock, so two workers could pop one queued trial and both run it
    (the second then failed on the finished trial, a traceback): the pick holds a file lock."""
    import fcntl
    import threading

    tune_module = load_bench("tuning.tune")
    config = {"storage": f"sqlite:///{tmp_path}/tune.db"}
    fd = os.open(tmp_path / "tune.db.claim.lock", os.O_WRONLY | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)  # another worker is picking
    picked = threading.Event()

    def pick():
        with tune_module.claiming(config):
            picked.set()

    worker = threading.Thread(target=pick)
    worker.start()
    assert not picked.wait(0.5)  # it waits for the other worker
    os.close(fd)
    worker.join(10)
    assert picked.is_set()
    with tune_module.claiming({"storage": f"journal:{tmp_path}/journal.log"}):  # atomic itself: no lock
        assert not (tmp_path / "journal.log.claim.lock").exists()


def test_a_killed_workers_trial_fails_and_is_queued_again_once(tmp_path):
    tune_module = load_bench("tuning.tune")
    storage = f"sqlite:///{tmp_path}/tune.db"
    study = optuna.create_study(study_name="s", storage=storage, direction="maximize")
    trial = study.ask()
    trial.suggest_float("learning_rate", 1e-5, 1e-2, log=True)
    trial.set_user_attr("folder", "trial_0000")
    trial.set_user_attr("heartbeat", time.time() - tune_module.STALE_S - 1)  # its worker died
    fresh = study.ask()
    fresh.set_user_attr("heartbeat", time.time())  # a live worker's
    tune_module.retry_stale(study)
    tune_module.retry_stale(study)  # a second worker looking after the first: nothing more
    trials = study.get_trials(deepcopy=False)
    assert [t.state for t in trials] == [TrialState.FAIL, TrialState.RUNNING, TrialState.WAITING]
    assert trials[2].user_attrs == {"folder": "trial_0000", "retry_of": 0, "why": "its worker stopped"}
    assert trials[2].system_attrs["fixed_params"] == trials[0].params


def test_a_killed_worker_leaves_a_trial_that_the_next_command_takes_over(tmp_path):
    # kill -9 the (only) worker in the middle of trial 0: its trial stays "running", and its script, an
    # orphan, runs on. The next command finds the trial stale, queues it again, waits for the orphan to
    # end, and takes its result: the run is not redone.
    out = tmp_path / "tune"
    args = [*FAKE, "--trials", 2, "--jobs", 1, "--stale-after", 1, "--output-dir", out, "--", "--delay", 0.3]
    proc = subprocess.Popen(["bash", str(BENCHMARK), "--tune", *map(str, args)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env={**os.environ, "PYTHON": sys.executable})
    eval_csv = out / STUDY / "trial_0000" / "eval.csv"
    deadline = time.time() + TIMEOUT_S
    while not (eval_csv.exists() and len(read_rows(eval_csv)) >= 2):
        assert time.time() < deadline and proc.poll() is None
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    time.sleep(1.5)  # its heartbeat is now older than --stale-after
    again = tune(*args)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "trial 0: no heartbeat for 1 s, queued again" in again.stdout
    trials = trials_of(f"sqlite:///{out}/tune.db")
    assert trials[0].state == TrialState.FAIL
    retry = next(t for t in trials if t.user_attrs.get("retry_of") == 0)
    assert retry.state == TrialState.COMPLETE and retry.user_attrs["why"] == "its worker stopped"
    assert retry.params == trials[0].params and retry.value == pytest.approx(-100 + 1000 * retry.params["learning_rate"])
    assert (out / STUDY / "trial_0000" / "run.log").read_text().count("start:") == 1  # run once, by the orphan
    assert count(trials, TrialState.COMPLETE) == 2


@pytest.fixture(scope="module")
def one_trial(tmp_path_factory):
    """The output folder of a study of one finished trial (the tests that use it must leave it as it is)."""
    out = tmp_path_factory.mktemp("one_trial") / "tune"
    proc = tune(*FAKE, "--trials", 1, "--jobs", 1, "--output-dir", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out


@pytest.mark.parametrize("space, message", [
    ({"learning_rat": {"distribution": "log_uniform", "low": 1e-5, "high": 1e-2}}, "fake has no flag --learning-rat"),
    ({"learning_rate": {"distribution": "log_uniform", "low": 1e-2, "high": 1e-5}}, "must be below high"),
    ({"learning_rate": {"distribution": "log_uniform", "low": 0, "high": 1e-2}}, "a log scale needs low above 0"),
    ({"learning_rate": {"distribution": "normal", "low": 0, "high": 1}}, "needs a distribution"),
    ({"hidden_dim": {"distribution": "int", "low": 16.5, "high": 64}}, "needs whole low and high"),
    ({"hidden_dim": {"distribution": "categorical", "choices": []}}, "non-empty list of choices"),
    ({"seed": {"distribution": "int", "low": 1, "high": 9}}, "the tuner sets --seed itself"),
], ids=["unknown", "empty-range", "log-of-zero", "distribution", "int", "choices", "controlled"])
def test_a_bad_search_space_is_one_error_and_leaves_the_study_untouched(one_trial, tmp_path, assert_error_exit,
                                                                       space, message):
    out = one_trial
    db = out / "tune.db"
    digest = hashlib.sha256(db.read_bytes()).hexdigest()
    file = tmp_path / "space.json"
    file.write_text(json.dumps(space))
    proc = tune(*FAKE, "--trials", 2, "--jobs", 1, "--search-space", file, "--output-dir", out)
    assert message in assert_error_exit(proc, code=2)
    assert hashlib.sha256(db.read_bytes()).hexdigest() == digest


@pytest.mark.parametrize("args, message", [
    (["--storage", "sqlite:////no/such/folder/tune.db"], "cannot open the storage sqlite:////no/such/folder/tune.db"),
    (["--storage", "postgresql://nobody@127.0.0.1:1/tune"], "cannot open the storage postgresql://"),
    (["--search-space", "/no/such/space.yaml"], "cannot read the search space"),
    (["--total-timesteps", "50"], "below --eval-freq"),
    (["--", "--learning-rate", "1e-3"], "--learning-rate after -- is set by the tuner (tuned)"),
    (["--", "--seed", "3"], "--seed after -- is set by the tuner (per trial)"),
    (["--stale-after", "0.5"], "--stale-after must be at least 1 second"),
], ids=["sqlite-folder", "postgresql", "space-file", "no-evaluation", "tuned-flag", "controlled-flag", "stale"])
def test_bad_flags_are_one_error(tmp_path, assert_error_exit, args, message):
    proc = tune(*FAKE, "--trials", 1, "--output-dir", tmp_path / "tune", *args)
    assert message in assert_error_exit(proc, code=2)
    assert not (tmp_path / "tune" / "tune.json").exists()


def test_a_study_run_with_other_settings_is_refused(one_trial, assert_error_exit):
    out = one_trial
    digest = hashlib.sha256((out / "tune.db").read_bytes()).hexdigest()
    other = [*FAKE[:FAKE.index("--total-timesteps")], "--total-timesteps", "500", "--eval-freq", "100"]
    proc = tune(*other, "--trials", 2, "--output-dir", out)
    assert "was run with" in assert_error_exit(proc, code=2)
    assert hashlib.sha256((out / "tune.db").read_bytes()).hexdigest() == digest


def test_a_script_that_refuses_its_flags_stops_the_study(tmp_path, assert_error_exit):
    # fake.py exits 2 above a learning rate of 1: the first trial says why, the tuner stops
    space = tmp_path / "space.json"
    space.write_text(json.dumps({"learning_rate": {"distribution": "uniform", "low": 2, "high": 3}}))
    proc = tune(*FAKE, "--trials", 5, "--jobs", 1, "--search-space", space, "--output-dir", tmp_path / "tune")
    assert "fake refused its flags (exit 2: error: --learning-rate must be at most 1)" in assert_error_exit(proc, code=2)
    assert len(trials_of(f"sqlite:///{tmp_path}/tune/tune.db")) == 1


def test_a_slurm_array_of_workers_shares_one_study(slurm, tmp_path):
    out = tmp_path / "tune"
    storage = f"journal:{out}/journal.log"  # a journal file: what a shared file system holds best
    study = [*FAKE, "--trials", 6, "--storage", storage, "--output-dir", out]
    args = [*study, "--slurm", "--jobs", 2, "--cpus-per-task", 1, "--", "--delay", 0.2]
    proc = tune(*args, env=slurm)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    job_id = proc.stdout.split("submitted job array ")[1].split(":")[0]
    deadline = time.time() + TIMEOUT_S
    # requeue task 0 in the middle of a trial, as a preemption would: its trial must be queued again
    log0 = out / "slurm" / f"{job_id}_0.out"
    while not (log0.exists() and log0.read_text().count("started in") >= 2):
        assert time.time() < deadline, "task 0 never started its second trial"
        time.sleep(0.1)
    requeue_task_0_and_wait(job_id, slurm, deadline)
    trials = trials_of(storage)
    assert count(trials, TrialState.COMPLETE, TrialState.PRUNED) >= 6
    retried = [t for t in trials if t.user_attrs.get("why") == "interrupted"]
    assert retried and all(t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in retried), \
        [(t.number, t.state, t.user_attrs) for t in trials]
    assert "queued to resume" in log0.read_text()
    workers = {t.user_attrs["worker"] for t in trials}
    assert len(workers) >= 2, workers  # both tasks pulled trials (task 0 twice: before and after its requeue)
    for task in [0, 1]:
        assert "trial" in (out / "slurm" / f"{job_id}_{task}.out").read_text()
    report = tune(*study, "--report", "--", "--delay", 0.2)
    assert report.returncode == 0 and (out / STUDY / "tune.md").exists(), report.stdout + report.stderr
