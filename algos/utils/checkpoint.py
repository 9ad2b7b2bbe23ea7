"""What a run keeps on disk and resumes from: atomic saves of checkpoint.pt and model.pt, CPU loads,
the random states, and the CSV logs a resumed run continues."""

import csv
import os
import random

import numpy as np
import torch


def save_atomic(obj, path):
    """torch.save to a temporary file, then rename: a kill during the save keeps the old file."""
    tmp = f"{path}.tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint(path) -> dict:
    """checkpoint.pt with every tensor on the CPU, whichever device wrote it: the RNG states must be
    CPU tensors (set_rng_state and .numpy() reject others), and load_state_dict copies the rest to
    the training device. A GPU run's checkpoint so also resumes on a machine without that GPU."""
    return torch.load(path, map_location="cpu", weights_only=True)


def rng_state(device: torch.device) -> dict:
    """Python, numpy and torch random states, in types that torch.load(weights_only=True) accepts;
    on CUDA also the generator of the device in use, and of no other (get_rng_state_all would
    initialise every GPU of the machine, even under --no-cuda)."""
    np_state = np.random.get_state()
    state = {"python": random.getstate(), "numpy_key": torch.from_numpy(np_state[1].copy()),
             "numpy_rest": list(np_state[2:]), "torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict, device: torch.device):
    """Restore rng_state's states; the CUDA one only on a CUDA run (a CPU run never drew from it)."""
    random.setstate(state["python"])
    np.random.set_state(("MT19937", state["numpy_key"].numpy(), *state["numpy_rest"]))
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")
    if isinstance(cuda, list):  # older checkpoints: every visible GPU's state, device 0 first ([]: none)
        cuda = cuda[0] if cuda else None
    if cuda is not None and device.type == "cuda":
        torch.cuda.set_rng_state(cuda, device)


def cpu_state(module) -> dict:
    """module's state_dict with every tensor on the CPU: a model trained on a GPU loads without one."""
    return {k: v.detach().cpu() for k, v in module.state_dict().items()}


def saved(value):
    """A model.pt field as saved: a module's state_dict or a tensor on the CPU, detached (SAC's log alpha
    is read as a number); anything else as it is."""
    if isinstance(value, torch.nn.Module):
        return cpu_state(value)
    return value.detach().cpu() if isinstance(value, torch.Tensor) else value


def open_resumed_csv(path: str, header: list, start_step: int):
    """A CSV log (eval.csv, calibration.csv) opened for writing, with its header and the rows a
    resumed run wrote up to its checkpoint's step -> (file, writer, those rows)."""
    kept = []
    if start_step and os.path.exists(path):
        with open(path, newline="") as f:
            kept = [row for row in list(csv.reader(f))[1:] if row and int(row[0]) <= start_step]
    file = open(path, "w", newline="")
    writer = csv.writer(file)
    writer.writerows([header, *kept])
    file.flush()
    return file, writer, kept


def set_capturable(optimizer, capturable: bool):
    """The optimiser as this run needs it after load_state_dict, which copies the *saved* param
    groups' `capturable` (a GPU run's True onto a CPU-eager run, whose first step then raises; a
    CPU run's False onto a GPU run, silently): every group's flag set to `capturable`, and each
    state's `step` moved to where that flag wants it (the parameter's device, or the CPU)."""
    for group in optimizer.param_groups:
        group["capturable"] = capturable
        for p in group["params"]:
            state = optimizer.state.get(p, {})
            if torch.is_tensor(state.get("step")):
                state["step"] = state["step"].to(device=p.device if capturable else "cpu", dtype=torch.float32)
