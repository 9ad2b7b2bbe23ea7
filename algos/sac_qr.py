"""SAC with a quantile-regression critic at fixed fractions (QR-DQN style), single file.

Method: Grün et al. 2022, "Invariance to Quantile Selection in Distributional Continuous Control";
critic: Dabney et al. 2018 (QR-DQN); base algorithm: Haarnoja et al. 2018 (SAC, with automatic
entropy tuning). Each twin critic predicts N quantile values of the return distribution Z(s, a) at
the fixed fractions tau_hat_i = (2i + 1) / (2N); Q(s, a) is their mean.

    python algos/sac_qr.py --env HopperBulletEnv-v0 --n-quantiles 7

Choices the paper leaves open, and ours (one line of why each):
- Twin-critic target: per sample, the critic with the lower mean supplies all target atoms: the
  distributional clipped double-Q, so the target stays one coherent distribution.
- Actor: maximise min over both critics of Q - alpha log pi, as SAC. Target atoms: M = N, the target
  critic's quantiles at the same fractions, as QR-DQN. Loss: the sum of both critics' (as SB3).
- Hidden width 256: the paper's table prints 265, read as a typo for the usual 256.
- One learning rate (paper: 8e-4) for critic, actor and entropy coefficient; updates every step,
  polyak 0.005 every step, log std in [-20, 2]: SB3's SAC, which the paper's code followed.
- learning_starts 5000 uniform random steps: diverse data first (CleanRL's value; SB3's 100 lets
  early updates overfit a handful of transitions).
- Default N = 25: between the paper's 7 and 51; its main result is that N barely matters.
- A time-limit end (truncated) bootstraps from the real final observation; only terminated stops it.
- --risk: only the actor takes Q_beta, exact for the staircase: w_i = G((i+1)/N) - G(i/N), G = beta^-1.
Evaluation, calibration, stochastic tasks, risk, video, W&B, resume: docs/features.md (utils/).
"""

import math
from dataclasses import dataclass
from functools import partial
from typing import Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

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
    learning_rate: float = 8e-4
    """Adam learning rate of critic, actor and entropy coefficient (the paper's SAC-QR value)"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of actor and critic"""
    n_critics: int = 2
    """number of critics (the paper uses 2)"""
    kappa: float = 1.0
    """threshold of the quantile Huber loss"""
    alpha: float = 0.2
    """entropy coefficient (its start value when autotuned)"""
    autotune: bool = True
    """tune alpha automatically towards the target entropy -dim(A)"""


def check_args(args: Args):
    """The method's flags (utils.run checks the rest)."""
    checks.at_least_one(args, "n_quantiles", "buffer_size", "batch_size", "hidden_dim", "n_critics")
    checks.not_negative(args, "learning_starts", "alpha")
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


def bellman_target(rewards, terminated, next_atoms, next_log_prob, alpha, gamma: float):
    """Soft distributional Bellman target, one per target atom:

        T_j = r + gamma * (1 - terminated) * (Z'_j - alpha * log pi(a'|s'))

    rewards (B,), terminated (B,) in {0, 1}, next_atoms (B, M), next_log_prob (B,), alpha scalar
    -> (B, M). Only `terminated` stops bootstrapping: a time-limit end bootstraps.
    """
    soft_atoms = next_atoms - alpha * next_log_prob.unsqueeze(-1)
    return rewards.unsqueeze(-1) + gamma * (1 - terminated.unsqueeze(-1)) * soft_atoms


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

    def __init__(self, obs_dim, act_dim, hidden_dim, n_quantiles, n_critics, activation=nn.Tanh):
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
        return self.net(x.expand(self.n_critics, *x.shape))


class Actor(nn.Module):
    """Squashed Gaussian policy in the normalised action box [-1, 1]^A."""

    LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0

    def __init__(self, obs_dim, act_dim, hidden_dim, activation=nn.Tanh):
        super().__init__()
        self.trunk = nn.Sequential(
            nn.Linear(obs_dim, hidden_dim), activation(), nn.Linear(hidden_dim, hidden_dim), activation()
        )
        self.mean = nn.Linear(hidden_dim, act_dim)
        self.log_std = nn.Linear(hidden_dim, act_dim)

    def forward(self, obs):
        """A reparameterised sample a = tanh(mu + sigma * eps) and its log-density: (B, A), (B,)."""
        h = self.trunk(obs)
        mean = self.mean(h)
        log_std = self.log_std(h).clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)
        eps = torch.randn_like(mean)
        x = mean + log_std.exp() * eps
        gaussian_log_prob = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        # log(1 - tanh(x)^2) in a form that stays finite for large |x|
        log_det_tanh = 2 * (math.log(2) - x - F.softplus(-2 * x))
        return torch.tanh(x), (gaussian_log_prob - log_det_tanh).sum(-1)

    def act(self, obs):
        """The deterministic action tanh(mu), as used in evaluation."""
        return torch.tanh(self.mean(self.trunk(obs)))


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


def target_policy(actor, log_alpha, obs):
    """The policy the soft Bellman target describes: the stochastic actor -> (action, alpha log pi)."""
    action, log_prob = actor(obs.unsqueeze(0))
    return action[0], log_alpha.exp() * log_prob[0]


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
    critic = QuantileCritics(obs_dim, act_dim, args.hidden_dim, args.n_quantiles, args.n_critics).to(device)
    critic_target = QuantileCritics(obs_dim, act_dim, args.hidden_dim, args.n_quantiles, args.n_critics).to(device)
    critic_target.load_state_dict(critic.state_dict())
    critic_target.requires_grad_(False)
    capturable = args.compile and device.type == "cuda"  # optimiser state on the GPU, for the CUDA graphs
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, capturable=capturable)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, capturable=capturable)
    target_entropy = -float(act_dim)
    log_alpha = torch.tensor(math.log(args.alpha) if args.alpha > 0 else -30.0, device=device, requires_grad=True)
    alpha_opt = torch.optim.Adam([log_alpha], lr=args.learning_rate, capturable=capturable)
    taus = fixed_fractions(args.n_quantiles, device)
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)
    edges = torch.arange(args.n_quantiles + 1, device=device) / args.n_quantiles  # the steps' ends i / N
    risk_weights = None if args.risk == "neutral" else staircase_weights(edges, args.risk, run.risk_param)  # (N,)

    start_step = run.resume(dict(actor=actor, critic=critic, critic_target=critic_target, actor_opt=actor_opt,
                                 critic_opt=critic_opt, rb=rb, alpha_opt=alpha_opt), log_alpha=log_alpha)
    run.model = dict(hidden_dim=args.hidden_dim, n_quantiles=args.n_quantiles, n_critics=args.n_critics,  # model.pt: what algos/evaluate.py rebuilds from
                     actor=actor, critic=critic, log_alpha=log_alpha)
    writer, nonfinite = run.writer, run.nonfinite

    # The update: three plain functions of the method, compiled whole under --compile (on a GPU each
    # one CUDA graph). The batch is sampled outside them; they return device tensors, read only to log.
    huber_terms = compiled_kernel(quantile_huber_terms, args.compile)
    critic_params, target_params = list(critic.parameters()), list(critic_target.parameters())
    frozen_critic = frozen_view(critic)

    def update_critic(obs, actions, rewards, next_obs, terminated):
        """One Adam step of the critics on the quantile Huber loss -> (loss, mean predicted quantile)."""
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            next_actions, next_log_prob = actor(next_obs)
            next_quantiles = critic_target(next_obs, next_actions)  # (C, B, N)
            next_atoms = lower_critic_atoms(next_quantiles, next_quantiles.mean(-1))
            target = bellman_target(rewards, terminated, next_atoms, next_log_prob, alpha, args.gamma)
        quantiles = critic(obs, actions)  # (C, B, N)
        # the sum over critics of each critic's loss: the function averages over its leading dims
        critic_loss = quantile_huber_loss(quantiles, target, taus, args.kappa, huber_terms) * args.n_critics
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_opt.step()
        return critic_loss.detach(), quantiles.detach().mean()

    def update_actor(obs):
        """One Adam step of the actor on alpha log pi - min_k Q_beta,k (Q_beta = Q when neutral), one of alpha
        -> (actor loss, alpha loss)."""
        alpha = log_alpha.exp().detach()
        pi_actions, log_prob = actor(obs)
        # the critic is a constant of the actor's loss: its frozen view, no weight gradients
        q_pi = risk_q_value(frozen_critic(obs, pi_actions), risk_weights).min(dim=0).values  # (B,): Q_beta
        actor_loss = (alpha * log_prob - q_pi).mean()
        actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_opt.step()
        alpha_loss = -(log_alpha * (log_prob.detach() + target_entropy)).mean()
        if args.autotune:
            alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            alpha_opt.step()
        return actor_loss.detach(), alpha_loss.detach()

    @torch.no_grad()
    def update_target():
        """Polyak averaging theta' <- theta' + tau (theta - theta'), one fused op over all parameters."""
        torch._foreach_lerp_(target_params, critic_params, args.tau)

    # --compile: each compiled; on CUDA each then captured whole as one CUDA graph (utils.compile)
    update_critic, update_actor, update_target = (compile_update(fn, args.compile, device)
                                                  for fn in (update_critic, update_actor, update_target))

    def update(step):
        batch = rb.sample(args.batch_size)
        critic_loss, q_mean = update_critic(*batch)
        actor_loss, alpha_loss = update_actor(batch[0])
        update_target()
        nonfinite.record(step, critic_loss, actor_loss)
        if step % args.log_freq == 0:
            nonfinite.check()
            writer.add_scalar("losses/critic_loss", critic_loss.item(), step)
            writer.add_scalar("losses/actor_loss", actor_loss.item(), step)
            writer.add_scalar("values/q_mean", q_mean.item(), step)
            writer.add_scalar("losses/alpha", log_alpha.exp().item(), step)
            if args.autotune:
                writer.add_scalar("losses/alpha_loss", alpha_loss.item(), step)

    calibrate = Calibration(run, actor, partial(critic_distribution, critic), partial(target_policy, actor, log_alpha))
    obs = run.start()
    with run:  # every output is closed, and kept, however the loop ends
        for step in range(start_step + 1, args.total_timesteps + 1):
            if step <= args.learning_starts:
                action = np.random.uniform(-1.0, 1.0, act_dim).astype(np.float32)
            else:
                with torch.no_grad():
                    action, _ = actor(torch.as_tensor(obs, dtype=torch.float32, device=device).unsqueeze(0))
                action = action[0].cpu().numpy()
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
