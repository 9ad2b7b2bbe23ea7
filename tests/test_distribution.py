"""What the critic believes, as pictures (issue 39): utils/distribution.py, evaluate.py's --distribution
and --distribution-plot, and bench/experiments/quantile_functions.py.

The numbers drawn are the critic's own (the calibration hooks on a known model), the realised return
is the one the critic describes, the coverage shares are right on a synthetic case, every script's
short run records an MP4 whose frames carry the panel, and bad input stops with one error line."""

import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest
import torch

from tests.conftest import ALGOS, REPO_ROOT, TINY, load_algo, tiny_for, tiny_trained_runs, train_in_process

BASELINES = ["td3", "sac"]
ONE_EVAL = dict(total_timesteps=300, learning_starts=100, eval_freq=300, eval_episodes=1)
TASK = "InvertedPendulumBulletEnv-v0"  # PyBullet renders it headless; an untrained policy drops the pole fast


def distribution_module():
    import sys

    sys.path.insert(0, str(REPO_ROOT / "algos"))
    from utils import distribution

    return distribution


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """trained(name, env_id) -> the folder of a finished ONE_EVAL run, made once per module."""
    return tiny_trained_runs(tmp_path_factory, "dist", ONE_EVAL, TASK)


# ---------------------------------------------------------------------------------------------
# The math: the return the critic describes, the staircase's quantiles, the coverage
# ---------------------------------------------------------------------------------------------


def test_return_to_go_by_hand():
    """G_t = r_t + gamma (G_{t+1} - e_{t+1}): e_0 is not used (a_0 is given), G after the last step is 0."""
    d = distribution_module()
    g = d.return_to_go([1.0, 2.0, 3.0], [9.0, 0.5, 0.25], gamma=0.5)
    # G_2 = 3; G_1 = 2 + 0.5 (3 - 0.25) = 3.375; G_0 = 1 + 0.5 (3.375 - 0.5) = 2.4375
    np.testing.assert_array_equal(g, [2.4375, 3.375, 3.0])
    # no entropy terms (TD3): the plain discounted return-to-go
    np.testing.assert_allclose(d.return_to_go([1.0, 1.0, 1.0, 1.0], np.zeros(4), 0.9), [3.439, 2.71, 1.9, 1.0])


def test_staircase_quantiles_and_coverage_on_a_synthetic_case():
    d = distribution_module()
    # 4 equal atoms, given out of order: F^-1(u) = the smallest sorted atom whose cumulative weight reaches u
    atoms, weights = np.array([[3.0, 0.0, 2.0, 1.0]]), np.full((1, 4), 0.25)
    np.testing.assert_array_equal(d.staircase_quantiles(atoms, weights, [0.05, 0.25, 0.26, 0.75, 0.95]),
                                  [[0.0, 0.0, 1.0, 2.0, 3.0]])
    # unequal steps (FQF): weights 0.1, 0.6, 0.3 on atoms 10, 20, 30
    np.testing.assert_array_equal(d.staircase_quantiles([[10.0, 20.0, 30.0]], [[0.1, 0.6, 0.3]], [0.05, 0.25, 0.75, 0.95]),
                                  [[10.0, 20.0, 30.0, 30.0]])
    # 5 steps, the same distribution each: 50% band [0, 2], 90% band [0, 3]; returns inside or not
    atoms = np.tile([3.0, 0.0, 2.0, 1.0], (5, 1))
    weights = np.full((5, 4), 0.25)
    returns = np.array([-0.5, 0.0, 1.5, 2.5, 3.0])  # in 50%: 0.0, 1.5 (2 of 5); in 90%: 0.0, 1.5, 2.5, 3.0 (4 of 5)
    assert d.coverage(atoms, weights, returns) == {0.5: 2 / 5, 0.9: 4 / 5}
    assert d.band_levels(0.5) == (0.25, 0.75)


# ---------------------------------------------------------------------------------------------
# The numbers drawn are the critic's own: the hooks on a known model, along an episode
# ---------------------------------------------------------------------------------------------


def known_model(m, name, obs_dim=3, act_dim=1):
    """A model.pt's dict for random networks of script m (seeded), as utils.run.save_model writes it,
    and the script's own objects: (model, the critic's own critic_distribution, the target policy)."""
    from functools import partial

    torch.manual_seed(0)
    hidden, n, critics, embedding, cosines = 16, 5, 2, 8, 8
    model = dict(algo=name, env="Pendulum-v1", obs_dim=obs_dim, act_dim=act_dim, hidden_dim=hidden, n_critics=critics,
                 gamma=0.9)
    actor = m.Actor(obs_dim, act_dim, hidden)
    model["actor"] = actor.state_dict()
    if name.endswith("fqf"):
        critic = m.ImplicitQuantileCritics(obs_dim, act_dim, hidden, embedding, cosines, critics)
        fpn = m.FractionProposals(embedding, n, critics)
        with torch.no_grad():  # unequal fractions, so that the steps' widths are read, not assumed
            fpn.logits.weight.normal_()
        model.update(n_quantiles=n, embedding_dim=embedding, n_cosines=cosines, merge_hidden_dim=0, fpn=fpn.state_dict())
        own = partial(m.critic_distribution, critic, fpn)
    elif name.endswith("iqn"):
        critic = m.ImplicitQuantileCritics(obs_dim, act_dim, hidden, embedding, cosines, critics)
        model.update(n_quantiles=n, embedding_dim=embedding, n_cosines=cosines, merge_hidden_dim=0, fraction_sampling="pool")
        own = partial(m.critic_distribution, critic)
    elif name.endswith("qr"):
        critic = m.QuantileCritics(obs_dim, act_dim, hidden, n, critics)
        model.update(n_quantiles=n)
        own = partial(m.critic_distribution, critic)
    else:
        critic = m.Critics(obs_dim, act_dim, hidden, critics)
        own = partial(m.critic_distribution, critic)
    model["critic"] = critic.state_dict()
    if name.startswith("sac"):
        model["log_alpha"] = torch.tensor(-1.5)
        policy = partial(m.target_policy, actor, model["log_alpha"])
    else:
        actor_target = m.Actor(obs_dim, act_dim, hidden)
        model.update(actor_target=actor_target.state_dict(), policy_noise=0.2, noise_clip=0.5)
        policy = partial(m.target_policy, actor_target, 0.2, 0.5)
    return model, own, policy


@pytest.mark.parametrize("name", ["sac_qr", "td3_iqn", "sac_fqf", "td3"])
def test_the_pictures_numbers_are_the_critics_own(name):
    """One script of each strategy and a baseline: the hooks rebuilt from model.pt give the atoms, weights
    and Q of the script's own critic_distribution on the original networks, bit for bit, and an episode
    records exactly those at each of its (s_t, a_t); the fan's bands are the staircase's quantiles of them."""
    import gymnasium as gym

    d, m = distribution_module(), load_algo(name)
    model, own, policy = known_model(m, name)
    distribution, rebuilt_policy = d.distribution_hooks(m, name, model, torch.device("cpu"))
    torch.manual_seed(1)
    for _ in range(5):
        obs, action = torch.randn(3), torch.rand(1) * 2 - 1
        (x, w, q), (x_own, w_own, q_own) = distribution(obs, action), own(obs, action)
        np.testing.assert_array_equal(x, x_own)
        np.testing.assert_array_equal(w, w_own)
        assert q == q_own
    if name.endswith("fqf"):
        assert np.std(w) > 0.01  # unequal steps: the learned fractions' widths are what is drawn
    # the target policy is the script's, on the same networks: the same draws from the same seed
    with torch.no_grad():
        torch.manual_seed(2)
        a_rebuilt, e_rebuilt = rebuilt_policy(obs)
        torch.manual_seed(2)
        a_own, e_own = policy(obs)
    assert torch.equal(a_rebuilt, a_own) and float(e_rebuilt) == float(e_own)

    env = gym.make("Pendulum-v1", max_episode_steps=20)
    env.reset(seed=0)
    episode = d.act_episode(env, distribution, rebuilt_policy, model["gamma"], torch.device("cpu"))
    assert episode.length == 20 and episode.truncated and episode.frames is None
    for t in range(episode.length):
        x, w, q = own(torch.as_tensor(episode.observations[t]), torch.as_tensor(episode.actions[t]))
        np.testing.assert_array_equal(episode.atoms[t], x)
        np.testing.assert_array_equal(episode.weights[t], w)
        assert episode.q[t] == q
    # past the time limit the return goes on (the target bootstraps there): G_19 is not r_19 alone
    assert episode.returns[-1] != pytest.approx(episode.rewards[-1])
    # within the episode each step's return is its reward plus the discounted next one, less its entropy term
    np.testing.assert_allclose(episode.returns[:-1],
                               episode.rewards[:-1] + 0.9 * (episode.returns[1:] - episode.entropy_terms[1:]))
    env.close()


# ---------------------------------------------------------------------------------------------
# evaluate.py end to end: every script records the panel; the fan chart; bad input
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ALGOS + BASELINES)
def test_every_script_records_its_distribution_video(name, trained, evaluate_here, tmp_path):
    """A short trained run of each script: with --distribution the MP4's frames are the task's frame
    beside the panel (wider than without it, as high), one frame after the reset and one per step."""
    run_dir = trained(name)
    if name == "td3_qr":  # the frame without the panel, once (the task renders 320 x 240 for every script)
        plain = evaluate_here(run_dir, "--episodes", 1, "--video", tmp_path / "plain")
        assert plain.returncode == 0, plain.stderr
        assert iio.imread(tmp_path / "plain" / f"{name}-episode-0.mp4", index=0).shape == (240, 320, 3)
    proc = evaluate_here(run_dir, "--episodes", 1, "--video", tmp_path / "dist", "--distribution")
    assert proc.returncode == 0, proc.stderr
    length = int(proc.stdout.split("length ")[1].split()[0])
    path = tmp_path / "dist" / f"{name}-episode-0.mp4"
    n_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
    assert n_frames == length + 1
    with_panel = iio.imread(path, index=0)
    assert with_panel.shape[0] == 240 and with_panel.shape[1] > 320  # as high as the task's frame, wider
    assert with_panel[:, 320:].min() < 128  # the panel holds a drawing, not a blank


def test_fan_chart_and_its_coverage_line(trained, evaluate_here, tmp_path):
    run_dir = trained("sac_fqf")
    plot = tmp_path / "fan.png"
    proc = evaluate_here(run_dir, "--episodes", 1, "--distribution-plot", plot)
    assert proc.returncode == 0, proc.stderr
    assert "the return fell inside the central 50% band at" in proc.stdout and "90% band at" in proc.stdout
    image = iio.imread(plot)
    assert image.shape[0] > 300 and image.shape[1] > 600
    assert not (tmp_path / "videos").exists()  # no --video: nothing recorded


def test_pendulum_records_out_of_the_box(evaluate_here, tmp_path):
    """The quick-start task renders with pygame (requirements.txt), offscreen, no error line."""
    run_dir = tmp_path / "run"
    train_in_process(load_algo("td3_qr"), dict(tiny_for("td3_qr"), env="Pendulum-v1", **ONE_EVAL,
                                               output_dir=str(tmp_path), run_name="run"))
    proc = evaluate_here(run_dir, "--episodes", 1, "--video", tmp_path / "v", "--distribution")
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    frames = iio.imread(tmp_path / "v" / "td3_qr-episode-0.mp4", index=None)
    assert frames.shape[0] == 201 and frames.shape[1] == 500 and frames.shape[2] > 500  # 200 steps + the reset


def test_bad_input_stops_with_one_line(trained, evaluate_here, assert_error_exit, tmp_path):
    run_dir = trained("sac_qr")
    model = torch.load(run_dir / "model.pt", map_location="cpu", weights_only=True)
    old = tmp_path / "old" / "model.pt"
    old.parent.mkdir()
    torch.save({k: v for k, v in model.items() if k not in ("log_alpha", "gamma")}, old)  # as made before issue 39
    line = assert_error_exit(evaluate_here(old, "--distribution-plot", tmp_path / "fan.png"), 2)
    assert "lacks gamma, log_alpha" in line
    assert not (tmp_path / "fan.png").exists()
    line = assert_error_exit(evaluate_here(run_dir, "--distribution-plot", tmp_path / "no" / "such" / "fan.png"), 2)
    assert "no folder" in line
    assert "--video" in assert_error_exit(evaluate_here(run_dir, "--distribution"), 2)
    # the plain evaluation of the old model.pt still works: only the pictures need the new fields
    assert evaluate_here(old, "--episodes", 1).returncode == 0


def test_quantile_functions_side_by_side(trained, tmp_path, capsys):
    """bench/experiments/quantile_functions.py: each run's critic at the same states, the Q printed being
    the critic's own at (s, its own deterministic action); runs of two tasks are refused in one line."""
    from tests.conftest import load_bench

    side = load_bench("experiments.quantile_functions")
    runs = [trained("sac_qr"), trained("sac_iqn"), trained("td3_fqf")]
    out = tmp_path / "side.png"
    assert side.main([*map(str, runs), "--out", str(out), "--states", "3"]) == 0
    printed = [line for line in capsys.readouterr().out.splitlines() if " at step " in line]
    assert len(printed) == 3 * 3
    assert iio.imread(out).shape[1] > 900
    # the first state is the episode's start: sac_qr's Q there is its critic's, read as the hook reads it
    d, m = distribution_module(), load_algo("sac_qr")
    model = torch.load(runs[0] / "model.pt", map_location="cpu", weights_only=True)
    distribution, _ = d.distribution_hooks(m, "sac_qr", model, torch.device("cpu"), policy=False)
    evaluate = load_bench("paths").load_algo("evaluate")
    env = evaluate.make_env(TASK, None)
    env.reset(seed=TINY["seed"] + evaluate.EVAL_SEED_OFFSET)  # as the episode's: the first run's seed
    obs = torch.as_tensor(env.reset()[0], dtype=torch.float32)
    env.close()
    actor = m.Actor(model["obs_dim"], model["act_dim"], model["hidden_dim"])
    actor.load_state_dict(model["actor"])
    with torch.no_grad():
        _, _, q = distribution(obs, actor.act(obs))
    assert printed[0].startswith(f"sac_qr (seed {TINY['seed']}) at step 0: Q {q:.2f},")
    other = trained("sac_qr", "Pendulum-v1")
    assert side.main([str(runs[0]), str(other), "--out", str(out)]) == 2
    assert "different tasks" in capsys.readouterr().err
