"""bench/speed/gpu_check.py, the GPU check, on the CPU: its flag errors, an import that fails stopping it at
once, the summary of a stage that times out, the smoke line of a fallback, and bench/speed/speed.py's
parts the check relies on (calibration off, a fallback in its row, no pybullet for a MuJoCo id)."""

import math
import os
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT, Built, fake_sb3, load_bench

GPU_CHECK = REPO_ROOT / "bench" / "speed" / "gpu_check.py"


def gpu_check(*argv, pythonpath=(), limits=None, timeout=180):
    env = dict(os.environ)
    env.pop("GPU_CHECK_LIMITS", None)
    if limits is not None:
        env["GPU_CHECK_LIMITS"] = limits
    if pythonpath:
        env["PYTHONPATH"] = os.pathsep.join([*map(str, pythonpath), *filter(None, [env.get("PYTHONPATH")])])
    return subprocess.run([sys.executable, str(GPU_CHECK), *map(str, argv)], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("argv, message", [
    (["--wheels", "{tmp}/no-such-folder"], "--wheels: no such folder"),
    (["--wheels", "{tmp}"], "holds no .whl file"),
    (["--limit", "warmup=3"], "unknown stage 'warmup'"),
    (["--limit", "smoke=soon"], "is not STAGE=SECONDS"),
    (["--stages", "smoke bench"], "--stages: unknown stage(s) bench"),
    (["--measure", "150"], "--measure must be a positive multiple of 100"),
], ids=["missing-wheels", "no-wheels", "unknown-stage", "bad-seconds", "bad-stage", "bad-measure"])
def test_a_mistake_in_the_flags_is_one_error_line(argv, message, tmp_path, assert_error_exit):
    proc = gpu_check(*[a.format(tmp=tmp_path) for a in argv], "--out", tmp_path / "out")
    line = assert_error_exit(proc, 2)
    assert message in line, line
    assert not (tmp_path / "out").exists()  # checked before anything is written


def test_an_import_that_fails_stops_the_check_at_once(tmp_path, assert_error_exit):
    stand_in = tmp_path / "site" / "tyro"
    stand_in.mkdir(parents=True)
    (stand_in / "__init__.py").write_text("raise ImportError('tyro stands in for a wheel left out')\n")
    proc = gpu_check("--out", tmp_path / "out", pythonpath=[tmp_path / "site"])
    line = assert_error_exit(proc, 2)
    assert line.startswith("error: cannot import tyro (ImportError: tyro stands in for a wheel left out)"), line
    assert (tmp_path / "out" / "summary.txt").read_text().splitlines()[-1] == line
    assert sorted(f.name for f in (tmp_path / "out").iterdir()) == ["setup.log", "summary.txt"]  # no stage ran


def test_a_stage_that_times_out_leaves_its_summary(tmp_path):
    out = tmp_path / "out"
    # one limit through the environment, one through the flag
    proc = gpu_check("--out", out, "--stages", "smoke tests", "--algos", "td3_qr", "--limit", "tests=1",
                     limits="smoke=1")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("gpu_check: stages setup smoke tests; limits setup 20 s, smoke 1 s, tests 1 s")
    assert any(line.startswith("setup: ") for line in lines), proc.stdout
    assert any("td3_qr" in line and "TIMEOUT: killed after" in line for line in lines), proc.stdout
    assert any("TIMEOUT after" in line for line in lines if line.lstrip().startswith("resume and RNG")), proc.stdout
    assert lines[-1].startswith("gpu_check: FAILED in ")
    assert (out / "summary.txt").read_text().splitlines() == lines
    gc = load_bench("speed.gpu_check")
    files = [f.name for f in out.iterdir()]
    assert set(files) <= set(gc.OUT_FILES) and len(gc.OUT_FILES) <= 8, files
    assert "killed after 1 s" in (out / "tests.log").read_text()


def test_the_smoke_stage_on_the_cpu_runs_eager_and_says_why_not_compiled(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("on a GPU the smoke stage also compiles (the check itself shows it)")
    proc = gpu_check("--out", tmp_path, "--stages", "smoke", "--algos", "td3_qr")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = proc.stdout.splitlines()
    run = [line for line in lines if line.lstrip().startswith("td3_qr")]
    assert len(run) == 1 and "eager" in run[0] and "syncs/step n/a (CPU)" in run[0] and "steps/s" in run[0], lines
    assert any(line.strip().startswith("compiled: no GPU: not run") for line in lines), lines
    assert "GPU_CHECK_SMOKE" in (tmp_path / "smoke.log").read_text()


RESULT = dict(cuda=True, syncs_per_step=2.04, sps=712.3, warmup_s=40.0, compiled=["update_critic", "update_actor"],
              captured=["update_critic", "update_actor"], fallbacks=[], graph_breaks=11, graphs=11, final_return=1.0)


@pytest.mark.parametrize("changes, log, label", [
    ({}, "", "compiled "),
    ({"fallbacks": ["fallback to eager update_critic: RuntimeError"]}, "", "compiled-FALLBACK"),
    ({}, "warning: --compile failed (RuntimeError: no C++ compiler); running without it", "compiled-FALLBACK"),
    ({"captured": ["update_critic"], "fallbacks": ["fallback uncaptured update_actor: RuntimeError"]}, "",
     "compiled-FALLBACK-UNCAPTURED"),
    ({"captured": ["update_critic"]}, "", "compiled-UNCAPTURED"),
], ids=["captured", "fallback-event", "fallback-warning", "uncaptured-event", "uncaptured-silently"])
def test_a_smoke_line_never_shows_a_fallback_as_compiled(changes, log, label):
    gc = load_bench("speed.gpu_check")
    line, bad = gc.smoke_line("td3_qr", "compiled", dict(RESULT, **changes), log, 0, 50.0, 180)
    assert f" {label}" in line, line
    assert bad == (label != "compiled "), line
    if bad:
        assert "(not a compiled speed)" in line, line
    else:
        assert "CUDA graphs 2/2" in line and "syncs/step 2.04" in line and "dynamo graphs 11, breaks 11" in line, line


def test_speed_rows_are_read_from_bench_speed_output():
    gc = load_bench("speed.gpu_check")
    text = ("td3_qr (compiled) N=25: 712.3 steps/s\nsac_qr (compiled) N=25: 150.0 steps/s (FALLBACK to eager)\n"
            "sac_fqf (eager) N=25: nan steps/s (failed)\nsb3_td3: 99.0 steps/s\n")
    rows = gc.speed_rows(text)
    assert rows[:2] == [("td3_qr (compiled)", 712.3, ""), ("sac_qr (compiled)", 150.0, "FALLBACK to eager")]
    assert rows[2][0] == "sac_fqf (eager)" and math.isnan(rows[2][1]) and rows[2][2] == "failed" and len(rows) == 3


class FakeProc:
    returncode, stderr = 0, "warning: capturing update_actor as a CUDA graph failed (RuntimeError: sync); ..."


def test_speed_turns_calibration_off_and_marks_a_run_that_fell_back(monkeypatch):
    speed = load_bench("speed.speed")
    commands = []

    def fake_run(cmd, **kwargs):
        commands.append(cmd)
        return FakeProc()

    monkeypatch.setattr(speed.subprocess, "run", fake_run)
    monkeypatch.setattr(speed, "sps_between", lambda *args: 500.0)
    assert speed.time_script("sac_qr", "Hopper-v5", 25, 100, 200, 500, ["--compile"]) == (
        500.0, "NOT CAPTURED as a CUDA graph")
    assert commands[-1][commands[-1].index("--calibration-episodes") + 1] == "0"
    speed.time_script("sac_qr", "Hopper-v5", 25, 100, 200, 500, ["--calibration-episodes", "3"])
    assert commands[-1].count("--calibration-episodes") == 1  # the caller's, not doubled
    assert speed.fallback_note("warning: --compile failed (X); running without it") == "FALLBACK to eager"
    assert speed.fallback_note("all fine") == ""


def test_speed_peers_on_a_mujoco_task_need_no_pybullet(monkeypatch):
    speed = load_bench("speed.speed")

    fake_sb3(monkeypatch, "SAC")
    monkeypatch.setitem(sys.modules, "pybullet_envs_gymnasium", None)  # None: importing it raises
    with pytest.raises(Built):
        speed.time_peer("sb3_sac", "Pendulum-v1", 0, 100, 100, 100, "cpu")
