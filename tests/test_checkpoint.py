"""What a run keeps and resumes from, once (algos/utils/checkpoint.py, buffer.py, ensemble.py): atomic
saves, checkpoints loaded on the CPU whichever device wrote them, the random states, the CSV logs a
resumed run continues, the replay buffer and the twin critics' batched layers. Each script's resume
as a whole: tests/test_resume.py."""

import io
import os
import random

import numpy as np
import pytest
import torch

from tests.conftest import save_as_from_cuda, tensors
from utils.buffer import ReplayBuffer
from utils.checkpoint import cpu_state, load_checkpoint, open_resumed_csv, rng_state, save_atomic, set_rng_state
from utils.ensemble import EnsembleLinear, frozen_view

CPU = torch.device("cpu")


def test_save_atomic_keeps_the_old_file_when_a_save_fails(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_atomic({"step": 1}, path)
    assert torch.load(path, weights_only=True) == {"step": 1} and not os.path.exists(f"{path}.tmp")

    def killed(obj, target):  # a save that dies half-way, as a preempted job's
        with open(target, "wb") as f:
            f.write(b"half a file")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", killed)
    with pytest.raises(KeyboardInterrupt):
        save_atomic({"step": 2}, path)
    monkeypatch.undo()
    assert torch.load(path, weights_only=True) == {"step": 1}


def test_load_checkpoint_maps_a_gpu_checkpoint_to_the_cpu(tmp_path):
    torch.manual_seed(0)
    saved = {"actor": {"w": torch.randn(3, 2)}, "rb": {"obs": torch.randn(4, 3), "size": 4}, "step": 7,
             "log_alpha": torch.tensor(-1.5), "rng": rng_state(CPU)}
    path = tmp_path / "checkpoint.pt"
    save_as_from_cuda(saved, path)
    if not torch.cuda.is_available():  # the file does name a CUDA device
        with pytest.raises(RuntimeError, match="CUDA"):
            torch.load(path, weights_only=True)
    loaded = load_checkpoint(path)
    assert [where for where, t in tensors(loaded) if t.device.type != "cpu"] == []
    for (where, a), (_, b) in zip(tensors(saved), tensors(loaded), strict=True):
        assert torch.equal(a, b), where
    set_rng_state(loaded["rng"], CPU)  # CPU tensors: accepted as they are


def test_rng_state_round_trip_and_old_checkpoints(tmp_path):
    state = rng_state(CPU)
    assert "cuda" not in state  # a CPU run draws nothing from a CUDA generator
    draws = (random.random(), np.random.rand(), torch.rand(3))
    torch.save(state, tmp_path / "rng.pt")
    # the saved state, and the form of checkpoints before it: a list of the GPUs' states, [] without CUDA
    for restored in [load_checkpoint(tmp_path / "rng.pt"), dict(state, cuda=[])]:
        set_rng_state(restored, CPU)
        again = (random.random(), np.random.rand(), torch.rand(3))
        assert again[:2] == draws[:2]
        assert torch.equal(again[2], draws[2])


def test_cpu_state_moves_every_tensor_to_the_cpu():
    module = torch.nn.Linear(3, 2)
    state = cpu_state(module)
    assert state.keys() == module.state_dict().keys()
    assert all(t.device.type == "cpu" and not t.requires_grad for t in state.values())
    assert torch.equal(state["weight"], module.weight.detach())


def test_open_resumed_csv_keeps_the_rows_up_to_the_checkpoint(tmp_path):
    path = tmp_path / "eval.csv"
    path.write_text("step,value\n50,a\n100,b\n\n150,c\n")  # 150: written after the checkpoint at 100
    file, writer, kept = open_resumed_csv(path, ["step", "value"], 100)
    assert kept == [["50", "a"], ["100", "b"]]
    writer.writerow([150, "d"])
    file.close()
    assert path.read_text().splitlines() == ["step,value", "50,a", "100,b", "150,d"]
    file, _, kept = open_resumed_csv(path, ["step", "value"], 0)  # a new run: the header alone
    file.close()
    assert kept == [] and path.read_text().splitlines() == ["step,value"]
    file, _, kept = open_resumed_csv(tmp_path / "new.csv", ["step"], 100)  # resumed, but no file yet
    file.close()
    assert kept == [] and (tmp_path / "new.csv").read_text().splitlines() == ["step"]


# ---------------------------------------------------------------------------------------------
# The replay buffer
# ---------------------------------------------------------------------------------------------


def test_replay_buffer_packs_rows_and_round_trips():
    rb = ReplayBuffer(4, obs_dim=3, act_dim=2, device=CPU)
    rows = []
    for k in range(6):  # wraps around: the last 4 stay
        obs, act = np.full(3, k, np.float32), np.array([k, -k], np.float32)
        rows.append((obs, act, 0.5 * k, obs + 100, k % 2 == 1))
        rb.add(*rows[-1])
    assert (rb.size, rb.ptr) == (4, 2)
    obs, actions, rewards, next_obs, terminated = rb.fields(rb.data)
    assert [obs.shape, actions.shape, rewards.shape, next_obs.shape, terminated.shape] == [
        (4, 3), (4, 2), (4,), (4, 3), (4,)]
    for slot, k in zip(range(4), [4, 5, 2, 3]):  # slot i holds the latest row written there
        assert obs[slot].tolist() == [k] * 3 and actions[slot].tolist() == [k, -k]
        assert rewards[slot].item() == 0.5 * k and next_obs[slot].tolist() == [k + 100] * 3
        assert terminated[slot].item() == float(k % 2 == 1)
    batch = rb.sample(64)
    assert set(batch[2].tolist()) <= {2.0, 2.5, 1.0, 1.5}  # only stored rows, their fields together
    assert torch.equal(batch[3], batch[0] + 100)

    state = rb.state_dict()
    assert {key: state[key].shape for key in rb.FIELDS} == {
        "obs": (4, 3), "actions": (4, 2), "rewards": (4,), "next_obs": (4, 3), "terminated": (4,)}
    same = ReplayBuffer(4, obs_dim=3, act_dim=2, device=CPU)
    same.load_state_dict(state)
    assert (same.size, same.ptr) == (4, 2) and torch.equal(same.data, rb.data)
    # into a larger buffer (a finished run continued): the rows oldest first, the next add after them
    other = ReplayBuffer(8, obs_dim=3, act_dim=2, device=CPU)
    other.load_state_dict(state)
    assert (other.size, other.ptr) == (4, 4)
    assert [other.fields(other.data[:4])[0][i, 0].item() for i in range(4)] == [2, 3, 4, 5]
    with pytest.raises(ValueError, match="does not fit"):
        ReplayBuffer(2, obs_dim=3, act_dim=2, device=CPU).load_state_dict(state)
    # a copy: later adds leave it as it was
    saved = [x.clone() for x in (state[key] for key in rb.FIELDS)]
    rb.add(np.zeros(3, np.float32), np.zeros(2, np.float32), 9.0, np.zeros(3, np.float32), False)
    assert all(torch.equal(state[key], x) for key, x in zip(rb.FIELDS, saved))


def test_replay_buffer_state_holds_the_filled_rows_only():
    big = ReplayBuffer(100_000, obs_dim=3, act_dim=2, device=CPU)
    for k in range(6):
        big.add(np.full(3, k, np.float32), np.zeros(2, np.float32), 1.0, np.zeros(3, np.float32), False)
    state = big.state_dict()
    for key in big.FIELDS:
        # a slice saved as such brings its whole storage (the capacity): the fields are views of one
        # storage that holds the 6 filled rows of 2 * 3 + 2 + 2 floats and nothing else
        assert state[key].untyped_storage().nbytes() == 6 * 10 * 4, key
    file = io.BytesIO()
    torch.save(state, file)
    assert file.tell() < 10_000  # the capacity is 4 MB


# ---------------------------------------------------------------------------------------------
# The twin critics as one module
# ---------------------------------------------------------------------------------------------


def test_ensemble_linear_is_independent_linear_layers():
    torch.manual_seed(0)
    layer = EnsembleLinear(3, 4, 5)
    x = torch.randn(3, 6, 4)
    out = layer(x)
    assert out.shape == (3, 6, 5)
    for c in range(3):
        torch.testing.assert_close(out[c], x[c] @ layer.weight[c] + layer.bias[c])
    # nn.Linear's initialisation, U(-1/sqrt(in), 1/sqrt(in)), each member drawn on its own
    assert layer.weight.abs().max() <= 0.5 and layer.bias.abs().max() <= 0.5
    assert not torch.equal(layer.weight[0], layer.weight[1])


def test_frozen_view_shares_storage_and_has_no_parameters():
    torch.manual_seed(0)
    net = torch.nn.Sequential(EnsembleLinear(2, 3, 4), torch.nn.Tanh(), EnsembleLinear(2, 4, 1))
    x = torch.randn(2, 5, 3, requires_grad=True)
    frozen, first = frozen_view(net), frozen_view(net, members=1)
    assert not list(frozen.parameters())  # nothing for an optimiser or a checkpoint to pick up
    torch.testing.assert_close(frozen(x), net(x))
    torch.testing.assert_close(first(x[:1]), net(x)[:1])  # the first critic alone
    frozen(x).sum().backward()
    assert x.grad is not None and all(p.grad is None for p in net.parameters())
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1)
    torch.testing.assert_close(frozen(x), net(x))  # an optimiser step shows through
