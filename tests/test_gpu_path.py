"""The GPU path: checkpoints that resume whichever device wrote them, sweeps spread over the GPUs,
peers timed on the scripts' device.

Most of it is testable without a GPU: a checkpoint written on a GPU (its tensors tagged with a CUDA
device, as torch.save tags a GPU run's) resumes on the CPU from the command line here; every script
resumes from one, bit for bit, in tests/test_resume.py, and load_checkpoint and the random states are
tested in tests/test_checkpoint.py. The tests marked `needs_cuda` run the scripts on CUDA and skip,
saying why, where torch sees no GPU.
"""

import os
import shutil
import subprocess
import sys
import types

import pytest
import torch

from tests.conftest import REPO_ROOT, Built, fake_sb3, interrupted_run, load_algo, load_bench, read_rows, save_as_from_cuda, tensors, tiny_for

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(),
                                reason="needs a CUDA GPU: torch.cuda.is_available() is False here")

BUFFER_KEYS = ["obs", "next_obs", "actions", "rewards", "terminated"]
# The interrupted runs: Pendulum-v1, one checkpoint at CHECKPOINT_AT of STEPS, where the run stops
# as a preempted one would; evaluations every EVAL_FREQ steps, so some rows come before the stop.
STEPS, CHECKPOINT_AT, EVAL_FREQ = 200, 100, 50
CUDA_STEPS, CUDA_CHECKPOINT_AT = 500, 250


def run_args(algo, output_dir, **overrides) -> dict:
    """Args of a tiny CPU run of `algo` (a module) that stops for good at STEPS; overrides win."""
    args = dict(tiny_for(algo), env="Pendulum-v1", total_timesteps=STEPS, eval_freq=EVAL_FREQ,
                checkpoint_freq=CHECKPOINT_AT, cuda=False, output_dir=str(output_dir), run_name="run")
    return {**args, **overrides}



def test_a_gpu_checkpoint_resumes_on_the_cpu_from_the_command_line(tmp_path, run_script):
    # as a requeued SLURM task on a node without the GPU that wrote the checkpoint: `--resume`
    algo = load_algo("sac_qr")
    args = run_args(algo, tmp_path / "stopped")
    run_dir = interrupted_run(algo, args)
    shutil.copytree(run_dir, tmp_path / "run")
    ckpt_path = tmp_path / "run" / "checkpoint.pt"
    save_as_from_cuda(torch.load(ckpt_path, weights_only=True), ckpt_path)
    before = read_rows(tmp_path / "run" / "eval.csv")
    assert [int(row[0]) for row in before] == [50, 100]

    proc = run_script(algo, **dict(args, output_dir=str(tmp_path), resume=True))
    assert proc.returncode == 0, proc.stderr
    rows = read_rows(tmp_path / "run" / "eval.csv")
    assert [int(row[0]) for row in rows] == [50, 100, 150, 200]
    assert rows[:2] == before  # wall times included: kept from before the stop, not run again
    assert (tmp_path / "run" / "summary.json").exists()
    assert torch.load(ckpt_path, weights_only=True)["step"] == 200  # the last step's, kept: it can be continued


# ---------------------------------------------------------------------------------------------
# Sweeps over several GPUs, and the peers' device in bench/speed/speed.py
# ---------------------------------------------------------------------------------------------

# Stands in for the interpreter of the runs: says which GPUs it was given, and finishes its run.
FAKE_PYTHON = """#!/bin/bash
echo "CUDA_VISIBLE_DEVICES=${CUDA_VISIBLE_DEVICES-unset}"
while [ $# -gt 0 ]; do
  case "$1" in --output-dir) out=$2 ;; --run-name) name=$2 ;; esac
  shift
done
echo '{}' > "$out/$name/summary.json"
"""
# nvidia-smi -L of a machine with two GPUs, one of them split into MIG instances
TWO_GPUS = "GPU 0: NVIDIA H100 80GB HBM3 (UUID: GPU-a)\n  MIG 3g.40gb Device 0: (UUID: MIG-b)\n" \
           "GPU 1: NVIDIA H100 80GB HBM3 (UUID: GPU-c)\n"


def executable(path, text):
    path.write_text(text)
    path.chmod(0o755)
    return path


@pytest.mark.parametrize("visible, smi_output, extra, expected", [
    (None, TWO_GPUS, [], ["0", "1", "0", "1"]),  # four runs at once: two per GPU
    ("3,5", None, [], ["3", "5", "3", "5"]),  # the devices named, not nvidia-smi's
    ("1", TWO_GPUS, [], ["1"] * 4),  # restricted to one: every run inherits it
    (None, "GPU 0: NVIDIA H100 (UUID: GPU-a)\n", [], ["unset"] * 4),
    (None, None, [], ["unset"] * 4),  # nvidia-smi fails: no driver
    (None, TWO_GPUS, ["--", "--no-cuda"], ["unset"] * 4),
], ids=["two-gpus", "visible-list", "visible-one", "one-gpu", "no-driver", "no-cuda"])
def test_local_sweep_spreads_runs_over_gpus(visible, smi_output, extra, expected, tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    python = executable(tmp_path / "python", FAKE_PYTHON)
    executable(bin_dir / "nvidia-smi", "#!/bin/bash\n" + (f"printf '{smi_output}'\n" if smi_output else
                                                         "echo 'NVIDIA-SMI has failed' >&2; exit 9\n"))
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}
    env.pop("CUDA_VISIBLE_DEVICES", None)
    if visible is not None:
        env["CUDA_VISIBLE_DEVICES"] = visible
    out = tmp_path / "sweep"
    proc = subprocess.run([sys.executable, str(REPO_ROOT / "bench" / "sweep" / "sweep.py"), "--python", str(python),
                           "--algos", "td3_qr", "--envs", "Pendulum-v1", "--n-quantiles", "7", "--seeds", "4",
                           "--jobs", "4", "--total-timesteps", "10", "--output-dir", str(out), *extra],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    seen = []
    for seed in range(1, 5):
        log = (out / f"Pendulum-v1__td3_qr__N7__s{seed}" / "run.log").read_text()
        seen += [line.split("=", 1)[1] for line in log.splitlines() if line.startswith("CUDA_VISIBLE_DEVICES=")]
    assert seen == expected


def test_next_gpu_takes_the_least_busy_then_round_robin():
    sweep = load_bench("sweep.sweep")
    gpus = ["0", "1", "2"]
    running = lambda *on: [types.SimpleNamespace(gpu=g) for g in on]  # noqa: E731
    assert sweep.next_gpu(gpus, running(), 0) == 0
    assert sweep.next_gpu(gpus, running("0"), 1) == 1
    assert sweep.next_gpu(gpus, running("0", "2"), 0) == 1  # GPU 1 is free
    assert sweep.next_gpu(gpus, running("1"), 1) == 2  # a tie of 0 and 2: the turn is at 1, so 2
    assert sweep.next_gpu(gpus, running("1"), 0) == 0


def test_speed_times_the_peers_on_the_scripts_device(monkeypatch):
    speed = load_bench("speed.speed")
    default = "cuda" if torch.cuda.is_available() else "cpu"
    assert speed.scripts_device([]) == default
    assert speed.scripts_device(["--no-cuda"]) == "cpu"
    assert speed.scripts_device(["--no-cuda", "--hidden-dim", "64", "--cuda"]) == default

    fake_sb3(monkeypatch, "TD3")  # time_peer hands SB3 the device (stand-ins: SB3 need not be installed)
    for device in ["cpu", "cuda"]:
        with pytest.raises(Built) as built:
            speed.time_peer("sb3_td3", "Pendulum-v1", 0, 100, 100, 100, device)
        assert built.value.args[0]["device"] == device


# ---------------------------------------------------------------------------------------------
# On a GPU: a CUDA run, stopped and resumed, and its model on the CPU
# ---------------------------------------------------------------------------------------------


@needs_cuda
def test_cuda_run_resumes_and_its_model_loads_on_the_cpu(algo, tmp_path, run_script):
    args = run_args(algo, tmp_path, cuda=True, total_timesteps=CUDA_STEPS, eval_freq=CUDA_CHECKPOINT_AT,
                    checkpoint_freq=CUDA_CHECKPOINT_AT)
    run_dir = interrupted_run(algo, args)
    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
    cuda_state = ckpt["rng"]["cuda"]  # the generator of the device in use, and no list of all GPUs
    assert isinstance(cuda_state, torch.Tensor) and cuda_state.dtype == torch.uint8
    rb = torch.load(ckpt_path, weights_only=True)["rb"]  # each tensor where it was saved
    for key in BUFFER_KEYS:
        assert rb[key].device.type == "cpu" and rb[key].shape[0] == CUDA_CHECKPOINT_AT, key
    # the fields are views of one CPU copy of the filled rows (ReplayBuffer.state_dict), not of the
    # whole GPU buffer: one storage, of the filled rows' size
    assert len({rb[key].untyped_storage().data_ptr() for key in BUFFER_KEYS}) == 1
    width = sum(rb[key][0].numel() for key in BUFFER_KEYS)
    assert rb["obs"].untyped_storage().nbytes() == CUDA_CHECKPOINT_AT * width * rb["obs"].element_size()
    from utils.checkpoint import load_checkpoint

    assert [where for where, t in tensors(load_checkpoint(ckpt_path)) if t.device.type != "cpu"] == []

    proc = run_script(algo, **dict(args, resume=True))
    assert proc.returncode == 0, proc.stderr
    assert [int(row[0]) for row in read_rows(os.path.join(run_dir, "eval.csv"))] == [250, 500]
    assert os.path.exists(os.path.join(run_dir, "summary.json")) and not os.path.exists(ckpt_path)
    with open(os.path.join(run_dir, "config.json")) as f:
        assert '"device": "cuda"' in f.read()

    model = torch.load(os.path.join(run_dir, "model.pt"), map_location="cpu", weights_only=True)
    actor = algo.Actor(model["obs_dim"], model["act_dim"], model["hidden_dim"])
    actor.load_state_dict(model["actor"])
    with torch.no_grad():
        action = actor.act(torch.zeros(4, model["obs_dim"]))
    assert action.shape == (4, model["act_dim"]) and torch.isfinite(action).all()
    # written as CPU tensors: it loads where there is no GPU, without a map_location
    unmapped = torch.load(os.path.join(run_dir, "model.pt"), weights_only=True)
    assert [where for where, t in tensors(unmapped) if t.device.type != "cpu"] == []


@needs_cuda
def test_cuda_rng_state_is_that_of_the_device_in_use():
    from utils.checkpoint import rng_state, set_rng_state

    device = torch.device("cuda")
    state = rng_state(device)
    assert state["cuda"].device.type == "cpu"
    draws = torch.rand(3, device=device)
    set_rng_state(state, device)
    assert torch.equal(torch.rand(3, device=device), draws)
    # the old form, a list of every GPU's state, restores device 0's
    set_rng_state(dict(state, cuda=[state["cuda"]]), device)
    assert torch.equal(torch.rand(3, device=device), draws)


# Counts the host-device synchronisations between steps FIRST and LAST of a CUDA run (torch's sync
# debug mode warns at each): past compiling and the CUDA graphs' capture, before the last evaluation.
SYNC_COUNTER = """
import sys, warnings
import torch
sys.path.insert(0, sys.argv[1])
module = __import__(sys.argv[2])
from utils import run
args = module.Args(**eval(sys.argv[3]))
FIRST, LAST = int(sys.argv[4]), int(sys.argv[5])
count = 0
def count_syncs(message, *rest, **kwargs):
    global count
    count += "synchroniz" in str(message)
warnings.simplefilter("always")
warnings.showwarning = count_syncs
end_step = run.Run.end_step
def counting_end_step(self, step):
    end_step(self, step)
    if step == FIRST:
        torch.cuda.set_sync_debug_mode("warn")
    if step == LAST:
        torch.cuda.set_sync_debug_mode("default")
run.Run.end_step = counting_end_step
module.train(args)
print("SYNCS", count)
"""
FIRST, LAST = 300, 500


@needs_cuda
@pytest.mark.parametrize("compile", [False, True], ids=["eager", "compiled"])
def test_cuda_update_steps_do_not_synchronise(algo, compile, tmp_path):
    """200 update steps (after compiling and capturing, before the last evaluation) make at most the
    acting's two synchronisations per step (observation in, action out), and a few to spare: the
    update itself, its non-finite check and the replay buffer add none per step."""
    args = dict(tiny_for(algo), env="Pendulum-v1", total_timesteps=600, learning_starts=100,
                eval_freq=10**6, log_freq=10**6, checkpoint_freq=10**6, cuda=True, compile=compile,
                output_dir=str(tmp_path), run_name="syncs")
    proc = subprocess.run([sys.executable, "-c", SYNC_COUNTER, str(REPO_ROOT / "algos"),
                           algo.__name__.removeprefix("algos_"), repr(args), str(FIRST), str(LAST)],
                          capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    syncs = int(proc.stdout.rsplit("SYNCS", 1)[1])
    assert syncs <= 2 * (LAST - FIRST) + 5, syncs
