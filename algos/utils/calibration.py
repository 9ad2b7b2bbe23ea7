"""Calibration (--calibration-episodes K): is the critic's return distribution the return's?

At every evaluation, from one initial state s0 (its own random stream: training and eval.csv are the
same with and without it) and a0 = the evaluated policy's action there, the critic's distribution of
Z(s0, a0) is compared with K discounted returns of a0 and then the policy the Bellman target
describes. A time-limit end bootstraps in the target, so the rollouts go on past it until
gamma^t < 1e-3; a termination ends them. Logged: the exact 1-Wasserstein distance, and the predicted
Q minus the mean return (calibration.csv, TensorBoard, calibration.png).

A script gives two hooks: critic_distribution(obs, action) -> (atoms, weights, Q) of its critic, and
target_policy(obs) -> (action, the term its target subtracts: alpha log pi for SAC, 0 for TD3).
"""

import math
import os

import numpy as np
import torch

from tasks.stochastic import reseed_noise
from utils.checkpoint import open_resumed_csv
from utils.envs import make_env, to_env_action

DISCOUNT_FLOOR = 1e-3  # the rollouts stop when gamma^t falls below it
MAX_STEPS = 10_000  # and after at most this many steps (gamma = 1)
COLUMNS = ["step", "w1", "mean_error", "predicted_q", "return_mean", "return_std", "episodes"]


def wasserstein1(atoms_a, weights_a, atoms_b, weights_b) -> float:
    """The 1-Wasserstein distance between two distributions on the line, sum_j w_j delta(x_j) each, exactly:

        W1 = int_0^1 |F_a^-1(u) - F_b^-1(u)| du     (both quantile functions are staircases)

    atoms (n,), weights (n,) >= 0 summing to 1, in any order -> a float.
    """
    def staircase(atoms, weights):
        order = np.argsort(atoms, kind="stable")
        cumulative = np.cumsum(np.asarray(weights, dtype=np.float64)[order])
        return np.asarray(atoms, dtype=np.float64)[order], cumulative / cumulative[-1]

    xa, ca = staircase(atoms_a, weights_a)
    xb, cb = staircase(atoms_b, weights_b)
    edges = np.union1d(ca, cb)  # every step end of either, in (0, 1]
    lengths = np.diff(edges, prepend=0.0)
    middles = edges - lengths / 2  # F^-1 is constant on each piece: read it in the middle
    qa = xa[np.minimum(np.searchsorted(ca, middles), len(xa) - 1)]
    qb = xb[np.minimum(np.searchsorted(cb, middles), len(xb) - 1)]
    return float(np.sum(lengths * np.abs(qa - qb)))


def calibration_horizon(gamma: float) -> int:
    """Steps until gamma^t < DISCOUNT_FLOOR (at most MAX_STEPS)."""
    if gamma >= 1.0:
        return MAX_STEPS
    if gamma <= 0.0:
        return 1
    return min(MAX_STEPS, math.ceil(math.log(DISCOUNT_FLOOR) / math.log(gamma)))


def calibration_rollouts(env, first_action, policy, episodes: int, reset_seed: int, gamma: float, device):
    """`episodes` discounted returns from the state `env.reset(seed=reset_seed)` gives: first_action
    (normalised), then policy(obs tensor) -> (action (A,), log-prob term to subtract, already times
    alpha: 0 for TD3), through the time limit until gamma^t is negligible or a termination."""
    horizon = calibration_horizon(gamma)
    returns = []
    for k in range(episodes):
        env.reset(seed=reset_seed)
        reseed_noise(env, [reset_seed, k])
        action, total, discount = first_action, 0.0, 1.0
        for _ in range(horizon):
            obs, reward, terminated, _, _ = env.step(to_env_action(action, env.action_space))
            total += discount * float(reward)
            discount *= gamma
            if terminated:  # a time-limit end (truncated) bootstraps in the target: go on through it
                break
            with torch.no_grad():
                next_action, entropy_term = policy(torch.as_tensor(obs, dtype=torch.float32, device=device))
            action = next_action.cpu().numpy()
            total -= discount * float(entropy_term)
        returns.append(total)
    return np.array(returns)


def calibration_figure(atoms, weights, returns, step: int):
    """The critic's quantile function (a staircase) and the rollouts' empirical one, on one axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.4))
    for values, probs, label in [(atoms, weights, "critic"), (returns, np.full(len(returns), 1 / len(returns)), "rollouts")]:
        order = np.argsort(values, kind="stable")
        ends = np.cumsum(np.asarray(probs, dtype=np.float64)[order])
        ax.step(np.concatenate([[0.0], ends]), np.concatenate([[values[order][0]], values[order]]), where="pre", label=label)
    ax.set_xlabel("fraction tau")
    ax.set_ylabel("quantile of the return")
    ax.set_title(f"Z(s0, a0) at step {step}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


class Calibration:
    """calibrate(step): one measurement at an evaluation (nothing with --calibration-episodes 0).

    run: the utils.run.Run (its args, device, writer, folder); actor: its act(obs) gives a0;
    critic_distribution and target_policy: the script's hooks (see the module's docstring).
    """

    def __init__(self, run, actor, critic_distribution, target_policy):
        self.run, self.actor = run, actor
        self.critic_distribution, self.target_policy = critic_distribution, target_policy
        self.episodes = run.args.calibration_episodes
        if not self.episodes:
            return
        self.env = make_env(run.args.env, **run.noise)
        self.rng = np.random.default_rng([run.args.seed, 7, run.start_step])  # its own stream: s0's seeds
        self.file, self.csv, _ = open_resumed_csv(os.path.join(run.dir, "calibration.csv"), COLUMNS, run.start_step)
        run.on_close(self.close)

    def __call__(self, step: int):
        freq = self.run.args.calibration_freq
        if not self.episodes or (freq and step % freq):  # --calibration-freq: only at its multiples
            return
        device, writer = self.run.device, self.run.writer
        reset_seed = int(self.rng.integers(2**31 - 1))
        obs, _ = self.env.reset(seed=reset_seed)
        obs = torch.as_tensor(obs, dtype=torch.float32, device=device)
        with torch.no_grad():
            first_action = self.actor.act(obs)
        atoms, weights, q = self.critic_distribution(obs, first_action)
        # the rollouts' torch draws come from a fork of the generator: the training stream is untouched
        with torch.random.fork_rng(devices=[torch.cuda.current_device()] if device.type == "cuda" else []):
            torch.manual_seed(reset_seed)
            returns = calibration_rollouts(self.env, first_action.cpu().numpy(), self.target_policy,
                                           self.episodes, reset_seed, self.run.args.gamma, device)
        w1 = wasserstein1(atoms, weights, returns, np.full(len(returns), 1 / len(returns)))
        self.csv.writerow([step, f"{w1:.4f}", f"{q - returns.mean():.4f}", f"{q:.4f}", f"{returns.mean():.4f}",
                           f"{returns.std():.4f}", len(returns)])
        self.file.flush()
        writer.add_scalar("eval/calibration_w1", w1, step)
        writer.add_scalar("eval/calibration_mean_error", q - returns.mean(), step)
        fig = calibration_figure(atoms, weights, returns, step)
        fig.savefig(os.path.join(self.run.dir, "calibration.png"), dpi=100)
        writer.add_figure("eval/calibration", fig, step)  # closes the figure

    def close(self):
        self.env.close()
        self.file.close()
