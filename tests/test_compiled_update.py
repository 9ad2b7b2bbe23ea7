"""The update as three compiled functions (issue 12), per script: --compile computes what eager
computes, falls back to eager where compiling fails, and each script's critic works as a constant of
the actor's loss through a frozen view. The other pieces that make the update sync-free (the
device-side non-finite flag, the packed replay buffer) are tested once: tests/test_run.py,
tests/test_checkpoint.py."""

import numpy as np
import pytest
import torch
import torch._inductor.config

from tests.conftest import ALGOS, broken_compile, load_algo, tiny_for

# 20 updates after 50 random steps: the compiled and the eager run start from the same state (the
# same seed) and must end with the same networks, up to float reassociation by inductor.
SHORT = dict(env="Pendulum-v1", total_timesteps=70, learning_starts=50, eval_freq=70, log_freq=10)


# every script once (each compile costs 20-80 s here, most of it g++): at its defaults, but for two
# settings whose code paths differ under compile, each in the script that uses it most: cpw's bisection
# runs eagerly inside td3_fqf's compiled update (a graph break), Beta draws sac_iqn's fractions under
# wang. What they replace is compiled elsewhere: neutral risk in the 4 others, stratified fractions in td3_iqn.
SETTINGS = {"td3_fqf": dict(risk="cpw"), "sac_iqn": dict(risk="wang", tau_sampling="beta:0.3,0.3")}
CASES = [(name, SETTINGS.get(name, {})) for name in ALGOS]


@pytest.mark.parametrize("name,extra", CASES, ids=[name + "".join(f"-{v}" for v in extra.values()) for name, extra in CASES])
def test_compiled_update_matches_eager(name, extra, read_scalars, tmp_path, capsys):
    # inductor draws its own random numbers unless told to call torch's generators: with this the
    # target-policy noise, SAC's actions and IQN's fractions are the eager run's, so the runs compare
    # (in this process: the setting is inductor's config, not an environment variable)
    m = load_algo(name)
    models, scalars = {}, {}
    for compiled in (False, True):
        run_name = "compiled" if compiled else "eager"
        with torch._inductor.config.patch(fallback_random=True):
            m.train(m.Args(**dict(tiny_for(name), **SHORT, **extra, compile=compiled, output_dir=str(tmp_path), run_name=run_name)))
        models[compiled] = torch.load(tmp_path / run_name / "model.pt", weights_only=True)
        scalars[compiled] = read_scalars(tmp_path / run_name)
    assert "--compile failed" not in capsys.readouterr().err  # it really ran compiled
    for net in ("actor", "critic"):
        eager, compiled = models[False][net], models[True][net]
        assert eager.keys() == compiled.keys()
        for key in eager:
            torch.testing.assert_close(compiled[key], eager[key], rtol=1e-4, atol=1e-5)
    for tag in ("losses/critic_loss", "values/q_mean"):
        steps = [step for step, _ in scalars[False][tag]]
        assert steps == [step for step, _ in scalars[True][tag]] == [60, 70], tag
        np.testing.assert_allclose([v for _, v in scalars[True][tag]], [v for _, v in scalars[False][tag]],
                                   rtol=1e-4, atol=1e-5, err_msg=tag)


def test_compile_failure_falls_back_to_eager_for_the_whole_update(monkeypatch, tmp_path, capsys):
    """Where compiling fails (no C++ compiler, say) the run goes on eagerly, warning once per function."""
    m = load_algo("sac_qr")

    monkeypatch.setattr(m.torch, "compile", broken_compile)
    summary = m.train(m.Args(**dict(tiny_for("sac_qr"), **SHORT, compile=True, output_dir=str(tmp_path), run_name="r")))
    assert np.isfinite(summary["final_mean_return"])
    err = capsys.readouterr().err
    assert err.count("warning: --compile failed (RuntimeError: no C++ compiler found)") == 4, err  # the three update functions and the loss terms


def test_maybe_compile_falls_back_to_eager_once(monkeypatch, capsys):
    """utils.compile: off, the function itself; where compiling fails, a warning (its first line) and
    the eager function from then on; a failure of the function itself is raised, not swallowed."""
    from utils.compile import compiled_kernel, maybe_compile

    def double(x):
        return 2 * x

    assert maybe_compile(double, False) is double and compiled_kernel(double, False) is double
    monkeypatch.setattr(torch, "compile", broken_compile)
    fn = maybe_compile(double, True)
    assert [fn(torch.tensor(k)).item() for k in range(3)] == [0, 2, 4]
    err = capsys.readouterr().err
    assert err == "warning: --compile failed (RuntimeError: no C++ compiler found); running without it\n", err

    def broken(x):
        raise ValueError("the function's own bug")

    fn = maybe_compile(broken, True)
    for _ in range(2):
        with pytest.raises(ValueError, match="own bug"):
            fn(torch.tensor(1))


@pytest.fixture(params=ALGOS, ids=ALGOS)
def m(request):
    return load_algo(request.param)


def _critic_and_inputs(m):
    torch.manual_seed(0)
    obs, act = torch.randn(6, 3), torch.randn(6, 2)
    if hasattr(m, "QuantileCritics"):
        critic = m.QuantileCritics(3, 2, 16, 5, 2)
        return critic, lambda net, a: net(obs, a).mean(-1), act
    if hasattr(m, "FractionProposals"):
        critic = m.ImplicitQuantileCritics(3, 2, 16, 8, 8, 2)
        taus = torch.rand(2, 6, 4).sort(-1).values
        return critic, lambda net, a: net(net.state_action_features(obs, a), taus[: net.out.weight.shape[0]]).mean(-1), act
    critic = m.ImplicitQuantileCritics(3, 2, 16, 8, 8, 2)
    taus = torch.rand(5)
    return critic, lambda net, a: net(obs, a, taus).mean(-1), act


def test_frozen_view_is_the_critic_as_a_constant(m):
    from utils.ensemble import frozen_view

    critic, q, act = _critic_and_inputs(m)
    frozen = frozen_view(critic)
    act = act.requires_grad_(True)
    torch.testing.assert_close(q(frozen, act), q(critic, act))
    q(frozen, act).sum().backward()
    assert act.grad is not None and act.grad.abs().sum() > 0  # the gradient reaches the action
    assert all(p.grad is None for p in critic.parameters())  # and no weight of the critic
    with torch.no_grad():  # an optimiser step on the critic shows through: the view shares storage
        for p in critic.parameters():
            p.add_(0.1)
    torch.testing.assert_close(q(frozen, act), q(critic, act))
    assert not list(frozen.parameters())  # nothing for an optimiser or a checkpoint to pick up
    if "td3_" in m.__name__:
        first = frozen_view(critic, members=1)
        torch.testing.assert_close(q(first, act), q(critic, act)[:1])  # TD3's actor: critic 1 alone
