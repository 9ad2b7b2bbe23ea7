"""TD3 with a quantile-regression critic at fixed fractions (QR-DQN style), single file.

Method: Grün et al. 2022, "Invariance to Quantile Selection in Distributional Continuous Control";
critic: Dabney et al. 2018 (QR-DQN); base algorithm: Fujimoto et al. 2018 (TD3). Each twin critic
predicts N quantile values of the return distribution Z(s, a) at the fixed fractions
tau_hat_i = (2i + 1) / (2N); Q(s, a) is their mean.

    python algos/td3_qr.py --env HopperBulletEnv-v0 --n-quantiles 7

Choices the paper leaves open, and ours (one line of why each):
- Twin-critic target: per sample, the critic with the lower mean supplies all target atoms: the
  distributional clipped double-Q, so the target stays one coherent distribution.
- Actor: maximise the first critic's Q, as TD3. Target atoms: M = N, the target critic's quantiles
  at the same fractions, as QR-DQN. Loss: the sum of both critics' (as SB3).
- Hidden width 256: the paper's table prints 265, read as a typo; ReLU: the paper's table names it
  for this variant alone (tanh for the others). One learning rate (paper: 4e-4), as SB3 does.
- Critic updated every step; actor and both targets (polyak 0.005) every 2nd; target policy noise
  0.2 clipped at 0.5; exploration noise 0.1 (normalised box): TD3's values, kept by SB3.
- learning_starts 5000 uniform random steps: diverse data first (CleanRL's value; SB3's 100 lets
  early updates overfit a handful of transitions).
- Default N = 25: between the paper's 7 and 51; its main result is that N barely matters.
- A time-limit end (truncated) bootstraps from the real final observation; only terminated stops it.
- --risk: only the actor takes Q_beta, exact for the staircase: w_i = G((i+1)/N) - G(i/N), G = beta^-1.
Evaluation, calibration, stochastic tasks, risk, video, W&B, resume: docs/features.md (utils/).
"""

from dataclasses import dataclass
from functools import partial
from typing import Optional

import numpy as np
import torch
import torch.nn as nn

from utils import checks
from utils.buffer import ReplayBuffer
from utils.calibration import Calibration
from utils.compile import compile_update, compiled_kernel
from utils.envs import to_env_action
from utils.ensemble import EnsembleLinear, frozen_view
from utils.risk import staircase_weights
from utils.run import Run, RunArgs, main


@dataclass
class Args(RunArgs):
    n_quantiles: int = 25
    """number N of quantiles each critic predicts"""
    learning_starts: int = 5000
    """uniform random steps before learning starts"""
    buffer_size: int = 1_000_000
    """replay buffer capacity"""
    batch_size: int = 256
    """transitions per update"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """polyak coefficient of the target networks"""
    learning_rate: float = 4e-4
    """Adam learning rate of critic and actor (the paper's TD3-QR value)"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of actor and critic"""
    n_critics: int = 2
    """number of critics (the paper uses 2)"""
    kappa: float = 1.0
    """threshold of the quantile Huber loss"""
    policy_delay: int = 2
    """update the actor and the target networks every this many critic updates"""
    exploration_noise: float = 0.1
    """std of the Gaussian noise added to the actor's action while collecting data"""
    policy_noise: float = 0.2
    """std of the target policy smoothing noise"""
    noise_clip: float = 0.5
    """the target policy smoothing noise is clipped to [-noise_clip, noise_clip]"""


def check_args(args: Args):
    """The method's flags (utils.run checks the rest)."""
    checks.at_least_one(args, "n_quantiles", "buffer_size", "batch_size", "hidden_dim", "n_critics", "policy_delay")
    checks.not_negative(args, "learning_starts", "exploration_noise", "policy_noise", "noise_clip")
    checks.positive(args, "learning_rate", "kappa")
    checks.check_discount(args)


# ---------------------------------------------------------------------------------------------
# The math of the method
# ---------------------------------------------------------------------------------------------


def fixed_fractions(n_quantiles: int, device=None) -> torch.Tensor:
    """The QR-DQN fractions tau_hat_i = (2i + 1) / (2N), i = 0..N-1: shape (N,)."""
    i = torch.arange(n_quantiles, device=device, dtype=torch.float32)
    return (2 * i + 1) / (2 * n_quantiles)


def quantile_huber_terms(quantiles, target, taus, kappa: float):
    """The value of `quantile_huber_loss` and its gradient w.r.t. the quantiles, in one pass:

        d loss / d theta_i = -sum_j |tau_i - 1{u_ij < 0}| * clip(u_ij, -kappa, kappa) / (kappa * M * rows)

    quantiles (..., N), target (..., M), taus (..., N) with the same leading dims -> (scalar, (..., N)).
    Plain tensor code: under --compile, inductor fuses the pairwise (..., N, M) terms into one loop.
    """
    u = target.unsqueeze(-2) - quantiles.unsqueeze(-1)  # (..., N, M): u_ij = T_j - theta_i
    weight = torch.where(u < 0, 1 - taus.unsqueeze(-1), taus.unsqueeze(-1))  # |tau_i - 1{u_ij < 0}|
    clipped = u.clamp(-kappa, kappa)
    # clipped * (u - clipped / 2) is L_kappa(u): u^2/2 where |u| <= kappa, else kappa(|u| - kappa/2)
    weighted_clip = weight * clipped
    n_rows = quantiles.numel() // quantiles.shape[-1]
    scale = 1.0 / (kappa * u.shape[-1] * n_rows)
    loss = (weighted_clip * (u - 0.5 * clipped)).sum() * scale
    return loss, weighted_clip.sum(-1) * -scale


class _QuantileHuberLoss(torch.autograd.Function):
    # Autograd through the pairwise (B, N, M) tensors keeps several of them for the backward pass
    # (measured at B=256, N=M=100, two critics: 96 ms forward+backward); the gradient has a closed
    # form of size (B, N), computed in the same pass (28 ms; 2 ms under --compile).
    @staticmethod
    def forward(ctx, quantiles, target, taus, kappa, terms):
        loss, grad_quantiles = terms(quantiles, target, taus, kappa)
        ctx.save_for_backward(grad_quantiles)
        return loss

    @staticmethod
    def backward(ctx, grad_output):
        (grad_quantiles,) = ctx.saved_tensors
        return grad_output * grad_quantiles, None, None, None, None


def quantile_huber_loss(quantiles, target, taus, kappa: float = 1.0, terms=quantile_huber_terms) -> torch.Tensor:
    """Quantile Huber loss of predictions `quantiles` at fractions `taus` against target atoms.

        u_ij = T_j - theta_i
        rho_tau(u) = |tau - 1{u < 0}| * L_kappa(u) / kappa,
        L_kappa(u) = u^2 / 2 if |u| <= kappa else kappa * (|u| - kappa / 2)
        loss = mean over rows of  sum_i  mean_j  rho_{tau_i}(u_ij)

    quantiles (B, N) (or (..., B, N): every leading dimension counts as a row), taus broadcastable
    to quantiles' shape, target (B, M) broadcastable likewise; the target is never differentiated.
    `terms` computes value and gradient (quantile_huber_terms, or its compiled form). Returns a scalar.
    """
    target = target.expand(*quantiles.shape[:-1], target.shape[-1])
    taus = taus.expand_as(quantiles)
    return _QuantileHuberLoss.apply(quantiles, target.detach(), taus.detach(), float(kappa), terms)


def lower_critic_atoms(quantiles: torch.Tensor, q_values: torch.Tensor) -> torch.Tensor:
    """Per sample, the atoms of the critic with the lowest Q: distributional clipped double-Q.

        k*(b) = argmin_k Q_k(b),  atoms(b) = Z_{k*(b)}(b)

    quantiles (C, B, N), q_values (C, B) -> (B, N).
    """
    best = q_values.argmin(dim=0)  # (B,)
    return quantiles[best, torch.arange(quantiles.shape[1], device=quantiles.device)]


def bellman_target(rewards, terminated, next_atoms, gamma: float):
    """Distributional Bellman target, one per target atom:

        T_j = r + gamma * (1 - terminated) * Z'_j

    rewards (B,), terminated (B,) in {0, 1}, next_atoms (B, M) -> (B, M).
    Only `terminated` stops bootstrapping: a time-limit end bootstraps.
    """
    return rewards.unsqueeze(-1) + gamma * (1 - terminated.unsqueeze(-1)) * next_atoms


def risk_q_value(quantiles: torch.Tensor, weights: Optional[torch.Tensor]) -> torch.Tensor:
    """Q_beta of the critics' staircases at the fixed fractions (steps [i / N, (i + 1) / N)):

        Q_beta(s, a) = sum_i w_i theta_i(s, a),  w = staircase_weights(i / N)

    quantiles (C, B, N), weights (N,) -> (C, B); weights None (--risk neutral): the mean of the
    quantiles, Q itself.
    """
    return quantiles.mean(-1) if weights is None else (quantiles * weights).sum(-1)


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------


class QuantileCritics(nn.Module):
    """n_critics critics, each (s, a) -> N quantile values at the fixed fractions: (C, B, N)."""

    def __init__(self, obs_dim, act_dim, hidden_dim, n_quantiles, n_critics, activation=nn.ReLU):
        super().__init__()
        self.n_critics = n_critics
        self.net = nn.Sequential(
            EnsembleLinear(n_critics, obs_dim + act_dim, hidden_dim),
            activation(),
            EnsembleLinear(n_critics, hidden_dim, hidden_dim),
            activation(),
            EnsembleLinear(n_critics, hidden_dim, n_quantiles),
        )

    def forward(self, obs, action):
        x = torch.cat([obs, action], dim=-1)
        members = self.net[0].weight.shape[0]  # C, or fewer in a frozen_view(members=...)
        return self.net(x.expand(members, *x.shape))


class Actor(nn.Module):
    """Deterministic policy into the normalised action box [-1, 1]^A."""

    def __init__(self, obs_dim, act_dim, hidden_dim, activation=nn.ReLU):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden_dim), activation(), nn.Linear(hidden_dim, hidden_dim), activation(),
            nn.Linear(hidden_dim, act_dim), nn.Tanh(),
        )

    def forward(self, obs):
        return self.net(obs)

    def act(self, obs):
        """The deterministic action, as used in evaluation."""
        return self.net(obs)


# ---------------------------------------------------------------------------------------------
# The calibration hooks (utils.calibration): the critic's Z(s, a), and the policy the target describes
# ---------------------------------------------------------------------------------------------


@torch.no_grad()
def critic_distribution(critic, obs, action):
    """The critic's Z(s, a) for one (s, a): its N quantiles (of the critic with the lower Q), each
    of probability 1/N -> (atoms (N,), weights (N,), Q), numpy."""
    quantiles = critic(obs.unsqueeze(0), action.unsqueeze(0))[:, 0]  # (C, N)
    lower = quantiles.mean(-1).argmin()
    atoms = quantiles[lower].cpu().numpy()
    return atoms, np.full(len(atoms), 1 / len(atoms)), float(atoms.mean())


def target_policy(actor_target, policy_noise, noise_clip, obs):
    """The policy the Bellman target describes, a' = clip(mu'(s') + clip(eps)): the target actor plus
    clipped target-policy smoothing noise -> (action, 0: no entropy term)."""
    action = actor_target(obs)
    noise = (torch.randn(action.shape, device=action.device) * policy_noise).clamp(-noise_clip, noise_clip)
    return (action + noise).clamp(-1.0, 1.0), 0.0


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------


def train(args: Args) -> dict:
    """One whole run. Returns the final evaluation and where the outputs are."""
    check_args(args)
    run = Run(args, __file__)  # the run folder, the environments, the seeds, the device
    if run.summary:
        return run.summary  # --resume of a finished run
    env, device = run.env, run.device

    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    actor = Actor(obs_dim, act_dim, args.hidden_dim).to(device)
    actor_target = Actor(obs_dim, act_dim, args.hidden_dim).to(device)
    actor_target.load_state_dict(actor.state_dict())
    actor_target.requires_grad_(False)
    critic = QuantileCritics(obs_dim, act_dim, args.hidden_dim, args.n_quantiles, args.n_critics).to(device)
    critic_target = QuantileCritics(obs_dim, act_dim, args.hidden_dim, args.n_quantiles, args.n_critics).to(device)
    critic_target.load_state_dict(critic.state_dict())
    critic_target.requires_grad_(False)
    capturable = args.compile and device.type == "cuda"  # optimiser state on the GPU, for the CUDA graphs
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, capturable=capturable)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, capturable=capturable)
    taus = fixed_fractions(args.n_quantiles, device)
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)
    edges = torch.arange(args.n_quantiles + 1, device=device) / args.n_quantiles  # the steps' ends i / N
    risk_weights = None if args.risk == "neutral" else staircase_weights(edges, args.risk, run.risk_param)  # (N,)

    start_step = run.resume(dict(actor=actor, critic=critic, critic_target=critic_target, actor_opt=actor_opt,
                                 critic_opt=critic_opt, rb=rb, actor_target=actor_target))
    run.model = dict(hidden_dim=args.hidden_dim, n_quantiles=args.n_quantiles, n_critics=args.n_critics,  # model.pt: what algos/evaluate.py rebuilds from
                     actor=actor, critic=critic,
                     actor_target=actor_target, policy_noise=args.policy_noise, noise_clip=args.noise_clip)
    writer, nonfinite = run.writer, run.nonfinite

    # The update: three plain functions of the method, compiled whole under --compile (on a GPU each
    # one CUDA graph). The batch is sampled outside them; they return device tensors, read only to log.
    huber_terms = compiled_kernel(quantile_huber_terms, args.compile)
    online_params = list(critic.parameters()) + list(actor.parameters())
    target_params = list(critic_target.parameters()) + list(actor_target.parameters())
    first_critic = frozen_view(critic, members=1)

    def update_critic(obs, actions, rewards, next_obs, terminated):
        """One Adam step of the critics on the quantile Huber loss -> (loss, mean predicted quantile)."""
        with torch.no_grad():
            noise = (torch.randn_like(actions) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
            next_actions = (actor_target(next_obs) + noise).clamp(-1.0, 1.0)
            next_quantiles = critic_target(next_obs, next_actions)  # (C, B, N)
            next_atoms = lower_critic_atoms(next_quantiles, next_quantiles.mean(-1))
            target = bellman_target(rewards, terminated, next_atoms, args.gamma)
        quantiles = critic(obs, actions)  # (C, B, N)
        # the sum over critics of each critic's loss: the function averages over its leading dims
        critic_loss = quantile_huber_loss(quantiles, target, taus, args.kappa, huber_terms) * args.n_critics
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_opt.step()
        return critic_loss.detach(), quantiles.detach().mean()

    def update_actor(obs):
        """One Adam step of the actor on -Q_beta,1(s, pi(s)), the first critic's (distorted) mean -> the actor loss."""
        # the first critic only, as a constant of the actor's loss: its frozen view, no weight gradients
        quantiles = first_critic(obs, actor(obs))  # (1, B, N)
        # neutral: the mean of all B x N quantiles, as before --risk (a mean of row means rounds differently)
        actor_loss = -(quantiles.mean() if risk_weights is None else risk_q_value(quantiles, risk_weights).mean())  # Q_beta
        actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_opt.step()
        return actor_loss.detach()

    @torch.no_grad()
    def update_target():
        """Polyak averaging theta' <- theta' + tau (theta - theta') of critics and actor, one fused op."""
        torch._foreach_lerp_(target_params, online_params, args.tau)

    # --compile: each compiled; on CUDA each then captured whole as one CUDA graph (utils.compile)
    update_critic, update_actor, update_target = (compile_update(fn, args.compile, device)
                                                  for fn in (update_critic, update_actor, update_target))

    actor_loss = None  # until the first delayed actor update

    def update(step):
        nonlocal actor_loss
        batch = rb.sample(args.batch_size)
        critic_loss, q_mean = update_critic(*batch)
        if step % args.policy_delay == 0:
            actor_loss = update_actor(batch[0]).clone()  # kept for logging: a CUDA graph's output lives until its next replay
            update_target()
            nonfinite.record(step, critic_loss, actor_loss)
        else:
            nonfinite.record(step, critic_loss)
        if step % args.log_freq == 0:
            nonfinite.check()
            writer.add_scalar("losses/critic_loss", critic_loss.item(), step)
            if actor_loss is not None:  # the last actor update's
                writer.add_scalar("losses/actor_loss", actor_loss.item(), step)
            writer.add_scalar("values/q_mean", q_mean.item(), step)

    # a0 from the evaluated (online) actor, then the target actor, as the Bellman target follows it
    calibrate = Calibration(run, actor, partial(critic_distribution, critic),
                            partial(target_policy, actor_target, args.policy_noise, args.noise_clip))
    obs = run.start()
    with run:  # every output is closed, and kept, however the loop ends
        for step in range(start_step + 1, args.total_timesteps + 1):
            if step <= args.learning_starts:
                action = np.random.uniform(-1.0, 1.0, act_dim).astype(np.float32)
            else:
                with torch.no_grad():
                    action = actor(torch.as_tensor(obs, dtype=torch.float32, device=device)).cpu().numpy()
                noise = np.random.normal(0.0, args.exploration_noise, act_dim)
                action = np.clip(action + noise, -1.0, 1.0).astype(np.float32)
            next_obs, reward, terminated, truncated, info = env.step(to_env_action(action, env.action_space))
            # next_obs is the true successor also at a time limit: a single env does not autoreset
            rb.add(obs, action, reward, next_obs, terminated)
            obs = next_obs
            if terminated or truncated:
                run.log_episode(step, info)
                obs, _ = env.reset()

            if step > args.learning_starts:
                update(step)

            if run.evaluation_due(step):
                run.evaluate(step, actor)  # eval.csv, TensorBoard, model.pt
                calibrate(step)  # calibration.csv (--calibration-episodes)
            run.end_step(step)  # steps/s, checkpoint.pt every --checkpoint-freq, the progress bar
    return run.finish()


if __name__ == "__main__":
    main(train, Args)
