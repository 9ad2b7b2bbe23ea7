"""A checkpoint resumes on whichever device the run now has: the optimisers' `capturable` flag is the
resuming run's, not the one saved (issue 24). Faked on the CPU: a GPU run's checkpoint is a CPU-eager
run's with capturable=True saved in its optimisers' param groups (and their steps as device tensors)."""


import torch

from tests.conftest import interrupted_run, load_algo, read_rows, save_as_from_cuda, tiny_for
from utils.checkpoint import set_capturable

STEPS, CHECKPOINT_AT, EVAL_FREQ = 200, 100, 50
OPTIMISERS = {"sac_qr": ["actor_opt", "critic_opt", "alpha_opt"], "td3_fqf": ["actor_opt", "critic_opt", "fpn_opt"]}


def run_args(name, output_dir, **overrides):
    return {**tiny_for(name), "env": "Pendulum-v1", "total_timesteps": STEPS, "eval_freq": EVAL_FREQ,
            "checkpoint_freq": CHECKPOINT_AT, "cuda": False, "output_dir": str(output_dir), "run_name": "run", **overrides}



def with_capturable(ckpt, names, capturable: bool):
    """The checkpoint as a run with optimisers of `capturable` would have saved it."""
    for name in names:
        for group in ckpt[name]["param_groups"]:
            group["capturable"] = capturable
    return ckpt


def test_set_capturable_moves_the_steps():
    p = torch.nn.Parameter(torch.ones(3))
    opt = torch.optim.Adam([p], capturable=False)
    p.grad = torch.ones(3)
    opt.step()
    state = opt.state_dict()
    state["param_groups"][0]["capturable"] = True  # as saved by a GPU run
    opt.load_state_dict(state)
    assert opt.param_groups[0]["capturable"]  # what load_state_dict does: the saved flag wins
    set_capturable(opt, False)
    assert not opt.param_groups[0]["capturable"]
    step = opt.state[p]["step"]
    assert step.device.type == "cpu" and step.dtype == torch.float32 and float(step) == 1.0
    opt.step()  # eager, capturable off: no "params and state_steps must be on supported devices"
    assert float(opt.state[p]["step"]) == 2.0


def test_a_gpu_checkpoint_resumes_on_the_cpu_eagerly(tmp_path):
    """The bug of issue 24: without the fix the first eager Adam step raises."""
    for name in OPTIMISERS:
        algo = load_algo(name)
        args = run_args(name, tmp_path / name)
        run_dir = interrupted_run(algo, args)
        ckpt_path = f"{run_dir}/checkpoint.pt"
        save_as_from_cuda(with_capturable(torch.load(ckpt_path, weights_only=True), OPTIMISERS[name], True), ckpt_path)
        result = algo.train(algo.Args(**dict(args, resume=True)))
        assert result["steps"] == STEPS
        rows = read_rows(f"{run_dir}/eval.csv")
        assert [int(r[0]) for r in rows] == [50, 100, 150, 200]


def test_a_cpu_checkpoint_keeps_capturable_of_the_resuming_run(tmp_path, monkeypatch):
    """The other way round: a run whose optimisers are capturable (a GPU run) keeps them so after
    loading a checkpoint saved with capturable=False; faked on the CPU by recording what resume()
    leaves in the optimisers (a capturable CPU step would need compiling)."""
    from utils import run as run_module

    name = "sac_qr"
    algo = load_algo(name)
    args = run_args(name, tmp_path)
    run_dir = interrupted_run(algo, args)
    ckpt = torch.load(f"{run_dir}/checkpoint.pt", weights_only=True)
    assert not ckpt["actor_opt"]["param_groups"][0]["capturable"]

    seen = {}
    resume = run_module.Run.resume

    def resume_as_gpu_run(self, modules, **tensors):
        for key in OPTIMISERS[name]:
            for group in modules[key].param_groups:
                group["capturable"] = True  # as a CUDA run builds them
        start = resume(self, modules, **tensors)
        seen.update({key: [g["capturable"] for g in modules[key].param_groups] for key in OPTIMISERS[name]})
        seen.update({f"{key}.step": [s["step"].device.type for s in modules[key].state.values()] for key in OPTIMISERS[name]})
        raise KeyboardInterrupt  # stop here: a capturable step on the CPU is not what is tested

    monkeypatch.setattr(run_module.Run, "resume", resume_as_gpu_run)
    try:
        algo.train(algo.Args(**dict(args, resume=True)))
    except KeyboardInterrupt:
        pass
    for key in OPTIMISERS[name]:
        assert seen[key] == [True], (key, seen)  # not silently turned off by the checkpoint
        assert all(device == "cpu" for device in seen[f"{key}.step"])  # params' device (the CPU here)
