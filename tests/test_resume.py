"""Resume, per script: a run stopped after its checkpoint and resumed with --resume is, bit for bit,
the run that never stopped, also from a checkpoint a GPU run wrote; and what the checkpoint holds.

On tests.line_env:Line-v0, a deterministic task whose episodes all start at one state and last 25
steps: the checkpoint at step 100 falls on an episode boundary, so the new episode a resumed run
starts is the one the uninterrupted run starts there. The stopped run goes on to its evaluation at
step 150 and dies there: what it wrote after the checkpoint (a row of eval.csv, TensorBoard events)
must not survive the resume. Whatever a script leaves out of its checkpoint
(an optimiser, a target network, log alpha, the replay buffer, a random state) makes the two differ.
The machinery (load_checkpoint, the random states, open_resumed_csv, a finished run's --resume) is
tested once in tests/test_checkpoint.py and tests/test_run.py.
"""

import json
import os
import shutil

import pytest
import torch

from tests.conftest import interrupted_run, save_as_from_cuda, tensors, train_in_process

STEPS, CHECKPOINT_AT, EVAL_FREQ = 200, 100, 50
BUFFER_KEYS = ["obs", "next_obs", "actions", "rewards", "terminated"]


def resume_args(tiny_args, output_dir, run_name):
    return dict(tiny_args, env="tests.line_env:Line-v0", total_timesteps=STEPS, eval_freq=EVAL_FREQ,
                checkpoint_freq=CHECKPOINT_AT, log_freq=25, cuda=False, output_dir=str(output_dir), run_name=run_name)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """runs(algo, tiny_args) -> (uninterrupted run's folder and result, stopped run's folder, its
    checkpoint.pt as written), made once per script."""
    cache = {}

    def get(algo, tiny_args):
        if algo.__name__ not in cache:
            root = tmp_path_factory.mktemp(f"resume_{algo.__name__}")
            result = train_in_process(algo, resume_args(tiny_args, root, "whole"))
            stopped = interrupted_run(algo, resume_args(tiny_args, root, "stopped"), evaluations_after=1)
            ckpt = torch.load(os.path.join(stopped, "checkpoint.pt"), weights_only=True)  # each tensor where saved
            cache[algo.__name__] = (root / "whole", result, root / "stopped", ckpt)
        return cache[algo.__name__]

    return get


def test_checkpoint_holds_cpu_tensors_and_the_filled_buffer(algo, tiny_args, runs):
    _, _, stopped, ckpt = runs(algo, tiny_args)
    assert ckpt["step"] == CHECKPOINT_AT
    found = list(tensors(ckpt))
    assert len(found) > 10
    assert [where for where, t in found if t.device.type != "cpu"] == []
    assert "cuda" not in ckpt["rng"]  # a CPU run draws nothing from a CUDA generator
    for key in ["actor", "critic", "critic_target", "actor_opt", "critic_opt", "rb"]:
        assert key in ckpt, key
    rb = ckpt["rb"]
    assert rb["size"] == CHECKPOINT_AT < STEPS  # the capacity is STEPS: half of it is empty
    row_width = sum(rb[key].numel() // rb["size"] for key in BUFFER_KEYS)  # 2 S + A + 2 floats
    for key in BUFFER_KEYS:
        # the fields are views of one storage that holds the filled rows and nothing else
        assert rb[key].shape[0] == rb["size"], key
        assert rb[key].untyped_storage().nbytes() == rb["size"] * row_width * rb[key].element_size(), key


def test_resumed_run_is_the_run_that_never_stopped(algo, tiny_args, runs, tmp_path, read_eval_csv, read_scalars):
    """The stopped run's checkpoint, saved as a GPU run saves it (its tensors tagged cuda:0), resumes on
    the CPU; the resumed run's eval.csv and model.pt are the uninterrupted run's, bit for bit. The same
    seed gives the same run: the stopped run's evaluations before the stop are the uninterrupted run's."""
    whole, result, stopped, _ = runs(algo, tiny_args)
    _, whole_rows = read_eval_csv(whole / "eval.csv")
    # train() called directly returns the final evaluation and the folder
    assert [int(row[0]) for row in whole_rows] == [50, 100, 150, 200]
    assert result["run_dir"] == str(whole) and result["final_mean_return"] == pytest.approx(float(whole_rows[-1][1]), abs=1e-4)

    shutil.copytree(stopped, tmp_path / "stopped")
    ckpt_path = tmp_path / "stopped" / "checkpoint.pt"
    save_as_from_cuda(torch.load(ckpt_path, weights_only=True), ckpt_path)
    _, before = read_eval_csv(tmp_path / "stopped" / "eval.csv")
    assert [row[:3] for row in before] == [row[:3] for row in whole_rows[:3]]  # same seed, same evaluations

    train_in_process(algo, dict(resume_args(tiny_args, tmp_path, "stopped"), resume=True))
    _, rows = read_eval_csv(tmp_path / "stopped" / "eval.csv")
    assert rows[:2] == before[:2]  # wall times included: kept from before the checkpoint, not run again
    assert [row[:3] for row in rows] == [row[:3] for row in whole_rows]
    models = [torch.load(d / "model.pt", weights_only=True) for d in (whole, tmp_path / "stopped")]
    for net in ("actor", "critic"):
        for key, value in models[0][net].items():
            assert torch.equal(models[1][net][key], value), (net, key)
    assert (tmp_path / "stopped" / "summary.json").exists()
    assert torch.load(ckpt_path, weights_only=True)["step"] == STEPS  # the last step's, kept: it can be continued
    # TensorBoard: what the stopped run wrote after its checkpoint is hidden, no step is doubled
    scalars, whole_scalars = read_scalars(tmp_path / "stopped"), read_scalars(whole)
    for tag in ("eval/mean_return", "losses/critic_loss"):
        assert scalars[tag] == whole_scalars[tag], tag


# ---------------------------------------------------------------------------------------------
# A finished run continued to a larger total (issue 38): the longer run, resumed from its checkpoint
# ---------------------------------------------------------------------------------------------


def eval_rows(run_dir):
    """eval.csv's (step, mean, std) rows: the wall times differ between any two runs."""
    with open(os.path.join(run_dir, "eval.csv")) as f:
        return [line.split(",")[:3] for line in f.read().splitlines()[1:] if line]


def test_a_finished_run_continued_is_the_longer_run_resumed(algo, tiny_args, tmp_path):
    """A run of CHECKPOINT_AT steps, finished, then --resume with --total-timesteps STEPS, is from its
    last step on the run of STEPS steps interrupted after its checkpoint there and resumed: eval.csv
    and the final model, bit for bit; its rows up to CHECKPOINT_AT are the short run's. The replay
    buffer grew from CHECKPOINT_AT to STEPS rows, its contents and order kept."""
    short = resume_args(tiny_args, tmp_path, "continued")
    short["total_timesteps"] = CHECKPOINT_AT
    train_in_process(algo, short)
    run_dir = tmp_path / "continued"
    assert (run_dir / "summary.json").exists() and (run_dir / "checkpoint.pt").exists()  # kept: it can go on
    short_rows = eval_rows(run_dir)
    kept = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert kept["step"] == CHECKPOINT_AT and kept["rb"]["size"] == CHECKPOINT_AT and kept["rb"]["ptr"] == 0  # full
    result = train_in_process(algo, dict(short, total_timesteps=STEPS, resume=True))
    assert result["steps"] == STEPS

    stopped = interrupted_run(algo, resume_args(tiny_args, tmp_path, "longer"))  # right after its checkpoint
    train_in_process(algo, dict(resume_args(tiny_args, tmp_path, "longer"), resume=True))

    continued, longer = eval_rows(run_dir), eval_rows(stopped)
    assert [int(r[0]) for r in continued] == list(range(EVAL_FREQ, STEPS + 1, EVAL_FREQ))
    assert continued[: len(short_rows)] == short_rows
    assert continued == longer
    a = torch.load(run_dir / "model.pt", weights_only=True)
    b = torch.load(os.path.join(stopped, "model.pt"), weights_only=True)
    for (path, x), (_, y) in zip(tensors(a, "model"), tensors(b, "model")):
        assert torch.equal(x, y), path
    final = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert final["rb"]["size"] == STEPS and torch.equal(final["rb"]["obs"][:CHECKPOINT_AT], kept["rb"]["obs"])


def test_resume_refuses_a_run_made_with_another_method_flag(tmp_path, assert_error_exit):
    """A run made with --target-atom-weights equal (FQF's default before issue 47) is not continued at
    the new default: one `error:` line naming the flag as the run was made, status 2, its files
    untouched; with the flag given, it continues."""
    from tests.conftest import cli_flags, main_in_process, tiny_for

    args = dict(tiny_for("sac_fqf"), env="Pendulum-v1", total_timesteps=120, eval_freq=60, checkpoint_freq=60,
                output_dir=str(tmp_path), run_name="r")
    assert main_in_process("sac_fqf", cli_flags(**args, target_atom_weights="equal")).returncode == 0
    run = tmp_path / "r"
    before = {name: (run / name).read_bytes() for name in ("eval.csv", "config.json", "checkpoint.pt")}
    proc = main_in_process("sac_fqf", cli_flags(**dict(args, total_timesteps=180), resume=True))
    line = assert_error_exit(proc, code=2)
    assert "made with --target-atom-weights equal" in line, line
    assert {name: (run / name).read_bytes() for name in before} == before
    proc = main_in_process("sac_fqf", cli_flags(**dict(args, total_timesteps=180), resume=True,
                                                target_atom_weights="equal"))
    assert proc.returncode == 0, proc.stderr
    assert json.loads((run / "config.json").read_text())["total_timesteps"] == 180
