"""Each script exposes the names its users and tests import (algos/evaluate.py, bench/, tests/):
its Args (on utils.run.RunArgs), check_args, train, Actor, its critic class, quantile_huber_loss,
the two calibration hooks, and to_env_action; and it defines none of the machinery utils holds."""

import dataclasses
import inspect

import pytest
import torch.nn as nn

from tests.conftest import ALGOS, load_algo
from utils import buffer, calibration, checkpoint, checks, ensemble, envs, risk, run
from utils import compile as compile_

CRITIC = {"qr": "QuantileCritics", "iqn": "ImplicitQuantileCritics", "fqf": "ImplicitQuantileCritics"}
# the machinery a script once defined itself: now written once, in utils (a script may import it)
MACHINERY = {
    "make_env": envs, "to_env_action": envs, "evaluate": envs, "UserError": checks, "ReplayBuffer": buffer,
    "save_atomic": checkpoint, "load_checkpoint": checkpoint, "rng_state": checkpoint, "set_rng_state": checkpoint,
    "open_resumed_csv": checkpoint, "maybe_compile": compile_, "EnsembleLinear": ensemble, "frozen_view": ensemble,
    "wasserstein1": calibration, "calibration_horizon": calibration, "calibration_rollouts": calibration,
    "distortion": risk, "distortion_inverse": risk, "cpw_inverse": risk, "staircase_weights": risk,
    "NonFiniteFlag": run, "RunArgs": run, "main": run,
}


@pytest.mark.parametrize("name", ALGOS)
def test_script_exposes_its_names(name):
    m = load_algo(name)
    critic_name = CRITIC[name.split("_")[1]]
    names = ["Args", "check_args", "train", "Actor", critic_name, "quantile_huber_loss", "critic_distribution",
             "target_policy", "to_env_action"]
    missing = [n for n in names if not hasattr(m, n)]
    assert not missing, missing
    assert dataclasses.is_dataclass(m.Args) and issubclass(m.Args, run.RunArgs)
    assert issubclass(m.Actor, nn.Module) and issubclass(getattr(m, critic_name), nn.Module)
    for fn in ("train", "check_args"):
        assert list(inspect.signature(getattr(m, fn)).parameters) == ["args"], fn
    assert m.to_env_action is envs.to_env_action
    for hook in ("critic_distribution", "target_policy", "quantile_huber_loss"):
        assert inspect.isfunction(getattr(m, hook)) and getattr(m, hook).__module__ == m.__name__, hook


@pytest.mark.parametrize("name", ALGOS)
def test_script_defines_no_machinery(name):
    """A name of the machinery in a script is utils' own object, imported; never a copy."""
    m = load_algo(name)
    copies = [key for key, module in MACHINERY.items()
              if hasattr(m, key) and getattr(m, key) is not getattr(module, key)]
    assert not copies, copies
    defined = {key for key, value in vars(m).items()
               if (inspect.isfunction(value) or inspect.isclass(value)) and value.__module__ == m.__name__}
    assert not defined & set(MACHINERY), defined & set(MACHINERY)
