"""The update as three compiled functions (issue 12): --compile computes what eager computes; the
pieces that make it sync-free (a device-side non-finite flag, a packed replay buffer, the critic
as a constant of the actor's loss through a frozen view) do what they say."""

import io

import numpy as np
import pytest
import torch
import torch._inductor.config

from tests.conftest import ALGOS, broken_compile, load_algo, tiny_for

# 20 updates after 50 random steps: the compiled and the eager run start from the same state (the
# same seed) and must end with the same networks, up to float reassociation by inductor.
SHORT = dict(env="Pendulum-v1", total_timesteps=70, learning_starts=50, eval_freq=70, log_freq=10)


# the defaults in every script; and two settings whose code paths differ under compile: cpw's
# bisection runs eagerly inside the compiled update (a graph break), Beta draws the forced fractions
CASES = [(name, {}) for name in ALGOS] + [("td3_fqf", dict(risk="cpw")),
                                          ("sac_iqn", dict(risk="wang", tau_sampling="beta:0.3,0.3"))]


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


@pytest.fixture(params=ALGOS, ids=ALGOS)
def m(request):
    return load_algo(request.param)


def test_non_finite_flag_names_the_first_bad_step_and_only_when_checked(m):
    flag = m.NonFiniteFlag(torch.device("cpu"))
    flag.record(5, torch.tensor(1.0), torch.tensor(-2.0))
    flag.check()  # all finite: nothing
    flag.record(6, torch.tensor(1.0), torch.tensor(float("nan")))  # recorded, not raised: no sync here
    flag.record(7, torch.tensor(float("inf")))
    flag.record(8, torch.tensor(0.0))
    with pytest.raises(FloatingPointError, match=r"non-finite loss at step 6$"):
        flag.check()


def test_replay_buffer_packs_rows_and_round_trips(m):
    rb = m.ReplayBuffer(4, obs_dim=3, act_dim=2, device=torch.device("cpu"))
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
    other = m.ReplayBuffer(8, obs_dim=3, act_dim=2, device=torch.device("cpu"))
    other.load_state_dict(state)
    assert (other.size, other.ptr) == (4, 2)
    assert torch.equal(other.data[:4], rb.data)
    # a copy: later adds leave it as it was; saved, it holds the filled rows, not the capacity
    saved = [x.clone() for x in (state[key] for key in rb.FIELDS)]
    rb.add(np.zeros(3, np.float32), np.zeros(2, np.float32), 9.0, np.zeros(3, np.float32), False)
    assert all(torch.equal(state[key], x) for key, x in zip(rb.FIELDS, saved))
    big = m.ReplayBuffer(100_000, obs_dim=3, act_dim=2, device=torch.device("cpu"))
    for row in rows:
        big.add(*row)
    file = io.BytesIO()
    torch.save(big.state_dict(), file)
    assert file.tell() < 10_000  # 6 rows of 10 floats and the file's overhead; the capacity is 4 MB


def _critic_and_inputs(m):
    torch.manual_seed(0)
    obs, act = torch.randn(6, 3), torch.randn(6, 2)
    if hasattr(m, "fixed_fractions"):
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
    critic, q, act = _critic_and_inputs(m)
    frozen = m.frozen_view(critic)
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
        first = m.frozen_view(critic, members=1)
        torch.testing.assert_close(q(first, act), q(critic, act)[:1])  # TD3's actor: critic 1 alone
