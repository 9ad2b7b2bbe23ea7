"""TD3 with an implicit quantile critic at sampled fractions (IQN style), single file.

Method: Grün et al. 2022, "Invariance to Quantile Selection in Distributional Continuous Control";
critic: Dabney et al. 2018 (IQN); base algorithm: Fujimoto et al. 2018 (TD3). Each twin critic
takes a fraction tau as an input and predicts the quantile value Z(s, a, tau) = F^{-1}_{Z(s, a)}(tau);
it is trained at N fractions tau ~ U(0, 1) sampled afresh for every forward pass; Q(s, a) is the
mean over sampled fractions.

    python algos/td3_iqn.py --env HopperBulletEnv-v0 --n-quantiles 7

Choices the paper leaves open, and ours (one line of why each):
- Twin-critic target: per sample, the critic whose quantiles have the lower mean supplies all target
  atoms: the distributional form of clipped double-Q, so the target stays one coherent distribution.
- Actor objective: maximise the first critic's Q (mean of its quantiles), as TD3.
- Target atoms: the target critic at N' fresh fractions tau' ~ U(0, 1), as IQN; N' = N by default
  (--n-target-quantiles, 0 meaning "same as N", like --threads 0), so one flag sets the resolution.
- Actor's Q: the mean over K fresh fractions, K = N by default (--n-policy-quantiles; IQN used 32):
  one flag sets the resolution of the whole method.
- Fractions per row, as IQN (--fraction-sampling pool, the default): every pass draws a fresh
  stratified pool of P = 128 fractions (k + U_k) / P, embeds it once, and each row keeps its own N
  of them, drawn uniformly with replacement: each fraction is U(0, 1), and what the rows share (the
  pool) is nearly uniform, so the batch average reduces the fractions' noise almost as per-row IQN
  does. Measured (README, "Sampled fractions per row"): critic-gradient variance 1.0x, 1.4x, 1.5x
  exact per-row IQN's at N = 7, 51, 100, against 74-79x with one set shared by the batch; quantiles at
  all P pool fractions are one (C, B, E) x (C, E, P) matmul per pass, whatever N: at N = 51, 1.46x
  (td3) and 1.23x (sac) QR's time per step, where P = 256 (variance 1.1x) costs td3 1.58x.
  `per-row` (IQN exactly: B x N embeddings, 5.8x sac_qr's time at N = 51) and `shared` (one set
  for the whole batch, this project's first version) stay for comparison.
- Forced fractions (--tau-sampling, default uniform): only the fractions the critic is trained at;
  the target's stay U(0, 1), so that the target keeps describing the whole return distribution and
  only the fit is forced (--tau-sampling-target forces them too: the same clustered:K, the same K
  points), and the actor's stay U(0, 1), so that its objective stays Q (a distorted objective is
  --risk's). Away from uniform, the pool of --fraction-sampling pool is P iid draws from the
  distribution (not stratified).
- Both critics see the same fractions in each row: their atoms are compared like for like.
- Sampled fractions are clamped into [eps, 1 - eps] (eps = 2^-23): torch.rand can return exactly 0.
- Merge: the features psi(s, a) (the second hidden layer's output, width E) times the fraction
  embedding phi(tau), element-wise, right before the linear output layer (E -> 1) (IQN merges one
  hidden layer earlier): then merge and output are one batched matmul (C, B, E) x (C, E, P) at
  the P pool fractions (N when shared), and no hidden layer runs B x N times.
- Embedding width E = 256 = the hidden width (--embedding-dim): the paper's 3136 is the size of the
  Atari IQN conv features (7 x 7 x 64), which a 2 x 256 MLP has no counterpart of.
- Fraction embedding phi_c(tau) = ReLU(W_c cos(pi i tau) + b_c), i = 0..63, one per critic, as IQN.
- Loss over the two critics: the sum of each critic's quantile Huber loss (as SB3 and CleanRL sum
  the two MSE losses).
- Hidden width 256: the paper's table prints 265, read as a typo for the usual 256 (--hidden-dim).
- tanh activations: the paper's table names tanh for every variant but TD3 with fixed fractions.
- One learning rate (paper: 2e-4) for critic and actor, as SB3 does.
- Critic updated every step; actor and both target networks (polyak 0.005) every 2nd step; target
  policy noise 0.2 clipped at 0.5; Gaussian exploration noise 0.1 (in the normalised action box):
  the TD3 paper's values, which SB3, followed by the paper's code, keeps.
- learning_starts 5000 uniform random steps: fills the buffer with diverse data first (CleanRL's
  value; SB3 uses 100, which lets early updates overfit a handful of transitions).
- Default N = 25: between the paper's 7 and 51; its main result is that N barely matters.
- Evaluation every 5000 steps by default (the paper: every 1000; benchmark.sh passes 1000): five
  deterministic episodes on Hopper cost about half as much time as 1000 training steps.
- Stochastic tasks (--reward-noise, --action-noise, --sticky-actions, --obs-noise; all off by
  default): wrappers on the training and the evaluation environment alike, each with its own random
  stream seeded at every seeded reset (from --seed, as the environments), so a run is reproducible.
- Risk (--risk, default neutral: the method as published): only the actor's objective takes the
  distorted value Q_beta (Dabney et al. 2018's distortions of the fractions); the critics' loss and
  the twin-critic choice of the target keep the mean Q, so the critics still learn the return
  distribution of the policy, now a risk-sensitive one; evaluation runs the actor, so it follows.
- Q_beta for IQN: the mean of the critic at beta(tau) for the actor's K fractions (as the IQN
  paper), an unbiased estimate; the loss's and the target's fractions stay U(0, 1).
- Calibration (--calibration-episodes K, at every evaluation): from one initial state s0 (its own
  random stream: training and eval.csv are the same with and without it) and a0 = the evaluated
  policy's action there, the critic's distribution of Z(s0, a0) (of the critic with the lower Q, the
  one whose atoms the target uses) is compared with K discounted returns of a0 and then the policy
  the Bellman target describes: the actor with the target-policy smoothing noise. A time-limit end
  bootstraps in the target, so the rollouts go on past it until gamma^t < 1e-3; a termination ends
  them. Logged: the exact 1-Wasserstein distance and predicted Q minus the mean return.
  The critic's distribution: its quantiles at the 100 fractions (2i + 1) / 200, each of probability 1/100.
- A time-limit end (truncated) bootstraps from the real final observation; only terminated stops it.
"""

import contextlib
import copy
import csv
import json
import logging
import math
import os
import random
import sys
import time
from dataclasses import asdict, dataclass
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm


@dataclass
class Args:
    env: str = "HopperBulletEnv-v0"
    """gymnasium id of the environment (Box action space); `module:EnvId` imports module first"""
    n_quantiles: int = 25
    """number N of sampled fractions each critic predicts quantiles at, per update"""
    n_target_quantiles: int = 0
    """number N' of fresh fractions the target critic is evaluated at (0: same as --n-quantiles)"""
    n_policy_quantiles: int = 0
    """number K of fresh fractions the actor's Q is the mean over (0: same as --n-quantiles)"""
    fraction_sampling: Literal["pool", "per-row", "shared"] = "pool"
    """how rows get their fractions: pool (each row its own N of a fresh stratified pool), per-row
    (each row N of its own, IQN exactly, costly), shared (one set for the whole batch)"""
    fraction_pool: int = 128
    """size P of the stratified pool of --fraction-sampling pool"""
    tau_sampling: str = "uniform"
    """distribution of the critic's training fractions: uniform, beta:A,B (Beta(A, B)) or clustered:K
    (K fixed random points plus a small jitter): forced fractions, the paper's open question"""
    tau_sampling_target: str = "uniform"
    """distribution of the target's fractions, as --tau-sampling (uniform keeps the whole target distribution)"""
    seed: int = 1
    """seed of the run (python, numpy, torch, environment)"""
    total_timesteps: int = 1_000_000
    """environment steps of the whole run"""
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
    learning_rate: float = 2e-4
    """Adam learning rate of critic and actor (the paper's TD3-IQN value)"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of actor and critic"""
    embedding_dim: int = 256
    """width E of the critic's state-action features (its second hidden layer) and fraction embedding"""
    n_cosines: int = 64
    """number of cosines cos(pi i tau), i = 0..n-1, the fraction embedding starts from"""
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
    reward_noise: float = 0.0
    """a stochastic task: the reward plus N(0, SIGMA^2), in training and evaluation (0: off)"""
    action_noise: float = 0.0
    """a stochastic task: N(0, SIGMA^2) on the executed action, in the normalised box [-1, 1], clipped (0: off)"""
    sticky_actions: float = 0.0
    """a stochastic task: with probability P the previous action is executed again (Machado et al. 2018; 0: off)"""
    obs_noise: float = 0.0
    """a stochastic task: N(0, SIGMA^2) on every observation the agent sees (0: off)"""
    risk: str = "neutral"
    """neutral, cvar, wang, cpw or power: the distortion of fractions in the actor's objective Q_beta (neutral: Q)"""
    risk_param: Optional[float] = None
    """eta of --risk (default: the IQN paper's cvar 0.25, wang -0.75, cpw 0.71, power -2.0)"""
    eval_freq: int = 5000
    """evaluate every this many environment steps"""
    eval_episodes: int = 5
    """deterministic episodes per evaluation"""
    calibration_episodes: int = 10
    """rollouts per evaluation that the critic's return distribution is compared with (0: off; see the header)"""
    output_dir: str = "runs"
    """folder that holds the run folders"""
    run_name: Optional[str] = None
    """name of this run's folder (default: env__algo__N__seed__time)"""
    resume: bool = False
    """continue from the run folder's checkpoint.pt if there is one (needs --run-name)"""
    checkpoint_freq: int = 50_000
    """write checkpoint.pt (networks, optimisers, replay buffer, RNG states) every this many steps"""
    cuda: bool = True
    """use the GPU when there is one"""
    compile: bool = True
    """torch.compile the whole update, as CUDA graphs on a GPU (a one-off 30-90 s, then faster steps)"""
    threads: int = 0
    """torch CPU threads (0: torch's default, one per core)"""
    progress: bool = True
    """show a progress bar (only when stderr is a terminal)"""
    log_freq: int = 100
    """write training scalars and steps/s every this many environment steps"""
    capture_video: bool = False
    """record the first episode of every --video-freq-th evaluation as videos/eval-step<step>-episode-<k>.mp4"""
    video_freq: int = 10
    """with --capture-video, record every this many evaluations (a rendered Hopper frame costs ~30x a step)"""
    track: bool = False
    """log the run to Weights & Biases: config, every TensorBoard scalar, the videos (pip install -r requirements-track.txt)"""
    wandb_project_name: str = "distributional-td3-sac"
    """the Weights & Biases project of --track"""
    wandb_entity: Optional[str] = None
    """the Weights & Biases entity (user or team) of --track (default: yours)"""


class UserError(Exception):
    """A mistake in the input: reported as one line, exit status 2, no traceback."""


# ---------------------------------------------------------------------------------------------
# The math of the method
# ---------------------------------------------------------------------------------------------


def sample_fractions(n: int, device=None, rows: Optional[int] = None) -> torch.Tensor:
    """n fractions tau ~ U(0, 1), strictly inside (0, 1): shape (n,), or (rows, n) all independent.

    torch.rand draws from [0, 1); the clamp to [eps, 1 - eps] keeps an exact 0 (and a 1 on devices
    whose generator rounds up) out, at a bias far below float32's resolution of the mean.
    """
    eps = torch.finfo(torch.float32).eps
    return torch.rand(n if rows is None else (rows, n), device=device).clamp_(eps, 1 - eps)


def stratified_pool(pool_size: int, device=None) -> torch.Tensor:
    """A fresh pool of P fractions, one in each of P equal strata:

        p_k = (k + U_k) / P,  U_k ~ U(0, 1),  k = 0..P-1                        -> (P,)

    An index k drawn uniformly gives p_k ~ U(0, 1); the pool covers (0, 1) evenly, so the rows that
    draw from it share an almost uniform set, not one random set as with shared fractions.
    """
    return (torch.arange(pool_size, device=device) + sample_fractions(pool_size, device)) / pool_size


def draw_fractions(scheme: str, rows: int, n: int, pool_size: int, device=None, sampler=None):
    """The fractions of one critic pass over a batch of `rows`, as (taus, index) for the critic:

        pool     taus = stratified_pool(P) (P,), index (rows, n) iid uniform over 0..P-1:
                 row b is at taus[index[b]], n fractions of its own, each U(0, 1)
        per-row  taus (rows, n) iid U(0, 1), index None: IQN exactly (rows x n embeddings)
        shared   taus (n,) iid U(0, 1), index None: one set for every row

    With a sampler (--tau-sampling other than uniform) its draws replace the U(0, 1) ones: the pool
    is then P iid draws. Every critic of the pass uses the same fractions (compared like for like).
    """
    if scheme == "pool":
        taus = stratified_pool(pool_size, device) if sampler is None else sampler((pool_size,))
        return taus, torch.randint(pool_size, (rows, n), device=device)
    shape = (n,) if scheme == "shared" else (rows, n)
    if sampler is not None:
        return sampler(shape), None
    if scheme == "per-row":
        return sample_fractions(n, device, rows), None
    return sample_fractions(n, device), None


CLUSTER_JITTER = 0.01  # half-width of the uniform jitter around each centre of --tau-sampling clustered:K


def parse_tau_sampling(text: str, flag: str = "--tau-sampling"):
    """'uniform' -> ("uniform", ()), 'beta:A,B' -> ("beta", (A, B)), 'clustered:K' -> ("clustered", (K,));
    anything else (or A, B not positive, K below 1) is a UserError naming `flag`."""
    kind, _, rest = text.partition(":")
    try:
        if kind == "uniform" and not rest:
            return "uniform", ()
        if kind == "beta":
            a, b = (float(x) for x in rest.split(","))
            if a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b):
                return "beta", (a, b)
            raise UserError(f"{flag} beta:A,B needs A > 0 and B > 0, got {text!r}")
        if kind == "clustered" and int(rest) >= 1:
            return "clustered", (int(rest),)
    except ValueError:
        pass
    raise UserError(f"unknown {flag} {text!r}: uniform, beta:A,B (e.g. beta:0.3,0.3) or clustered:K (e.g. clustered:3)")


def fraction_sampler(text: str, seed: int, device=None):
    """The distribution of fractions `text` names (parse_tau_sampling), as a function shape -> fractions
    strictly inside (0, 1); None for uniform (draw_fractions' own draws, stratified pool included):

        beta:A,B     tau ~ Beta(A, B)
        clustered:K  tau = c_k + U(-0.01, 0.01), k uniform over 0..K-1, the centres c_k ~ U(0.01, 0.99)
                     drawn once from `seed` (the same on a resumed run)
    """
    kind, params = parse_tau_sampling(text)
    eps = torch.finfo(torch.float32).eps
    if kind == "uniform":
        return None
    if kind == "beta":
        beta = torch.distributions.Beta(torch.tensor(params[0], device=device), torch.tensor(params[1], device=device))
        return lambda shape: beta.sample(shape).clamp_(eps, 1 - eps)
    generator = torch.Generator().manual_seed(seed)
    low, high = CLUSTER_JITTER, 1 - CLUSTER_JITTER
    centres = (low + (high - low) * torch.rand(params[0], generator=generator)).to(device)

    def clustered(shape):
        k = torch.randint(len(centres), shape, device=device)
        jitter = (2 * torch.rand(shape, device=device) - 1) * CLUSTER_JITTER
        return (centres[k] + jitter).clamp_(eps, 1 - eps)

    return clustered


def row_fractions(taus: torch.Tensor, index: Optional[torch.Tensor]) -> torch.Tensor:
    """Each row's fractions, for the loss: taus[index] (rows, n) from a pool; else taus itself
    ((rows, n) per row, or (n,) shared, which broadcasts over the rows)."""
    return taus if index is None else taus[index]


def cosine_features(taus: torch.Tensor, n_cosines: int) -> torch.Tensor:
    """The IQN cosine basis of fractions: cos(pi * i * tau), i = 0..n_cosines-1.

    taus (...,) -> (..., n_cosines); the i = 0 feature is the constant 1.
    """
    i = torch.arange(n_cosines, device=taus.device, dtype=taus.dtype)
    return torch.cos(math.pi * i * taus.unsqueeze(-1))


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


# Risk-sensitive policies (--risk): the actor maximises a distorted expectation of the return,
# Q_beta(s, a) = E_{tau ~ U(0, 1)}[F^-1_{Z(s, a)}(beta(tau))]; what the critic learns is unchanged.

RISK_PARAMS = {"cvar": 0.25, "wang": -0.75, "cpw": 0.71, "power": -2.0}  # --risk-param's defaults
CPW_MIN = 0.28  # below it, cpw's beta is not increasing (not a distortion of fractions)


def distortion(taus: torch.Tensor, risk: str, eta: float) -> torch.Tensor:
    """The distortion beta of fractions (Dabney et al. 2018, IQN, "Risk-sensitive reinforcement learning"):

        neutral  beta(tau) = tau
        cvar     beta(tau) = eta * tau                                        eta in (0, 1]
        wang     beta(tau) = Phi(Phi^-1(tau) + eta)                           eta < 0 averse, > 0 seeking
        cpw      beta(tau) = tau^eta / (tau^eta + (1 - tau)^eta)^(1 / eta)    eta in [0.28, 10]
        power    beta(tau) = tau^(1 / (1 + |eta|))         if eta >= 0        (seeking)
                             1 - (1 - tau)^(1 / (1 + |eta|))  if eta < 0      (averse)

    taus (...) in [0, 1] -> (...) in [0, 1], increasing, beta(0) = 0, beta(1) = 1.
    """
    if risk == "neutral":
        return taus
    if risk == "cvar":
        return eta * taus
    if risk == "wang":
        return torch.special.ndtr(torch.special.ndtri(taus) + eta)
    if risk == "cpw":
        up, down = taus.pow(eta), (1 - taus).pow(eta)
        return up / (up + down).pow(1 / eta)
    if eta >= 0:
        return taus.pow(1 / (1 + eta))
    return 1 - (1 - taus).pow(1 / (1 - eta))


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------


def frozen_view(module: nn.Module, members: Optional[int] = None) -> nn.Module:
    """`module` as a constant of a loss: a copy whose parameters are detached views of module's (the
    same storage: every optimiser step and checkpoint load shows through; no gradient reaches them),
    so gradients flow to its inputs only, without toggling requires_grad. members: only the first
    `members` critics of every (C, ...) ensemble parameter."""
    view = copy.deepcopy(module)
    for name, p in module.named_parameters():
        owner_name, _, attr = name.rpartition(".")
        owner = view.get_submodule(owner_name)
        del owner._parameters[attr]
        owner.register_buffer(attr, p.detach()[:members], persistent=False)
    return view


class EnsembleLinear(nn.Module):
    """n parallel linear layers, applied with one batched matrix product: (n, B, in) -> (n, B, out).

    The twin critics are one module so that each layer is one matmul for both (speed); each member
    is initialised as nn.Linear would be, independently.
    """

    def __init__(self, n: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, out_features).uniform_(-bound, bound))

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)


class ImplicitQuantileCritics(nn.Module):
    """n_critics critics, each (s, a, tau) -> the quantile value Z(s, a, tau): (C, B, N) for N taus.

        psi_c(s, a) = act(L2_c(act(L1_c([s, a]))))                 state-action features, width E
        phi_c(tau)  = ReLU(W_c cos(pi i tau) + b_c), i = 0..63     fraction embedding (64 cosines), width E
        Z_c(s, a, tau) = w_c . (psi_c(s, a) * phi_c(tau)) + b_c     Hadamard merge, linear output
    """

    def __init__(self, obs_dim, act_dim, hidden_dim, embedding_dim, n_cosines, n_critics, activation=nn.Tanh):
        super().__init__()
        self.n_critics, self.n_cosines = n_critics, n_cosines
        self.features = nn.Sequential(
            EnsembleLinear(n_critics, obs_dim + act_dim, hidden_dim),
            activation(),
            EnsembleLinear(n_critics, hidden_dim, embedding_dim),
            activation(),
        )
        self.fraction_embedding = nn.Sequential(EnsembleLinear(n_critics, n_cosines, embedding_dim), nn.ReLU())
        self.out = EnsembleLinear(n_critics, embedding_dim, 1)

    def merge(self, features, embedding):
        """Hadamard merge and output layer, for fractions shared by the rows, in one batched matmul:

            Z_c[b, n] = sum_e w_c[e] * psi_c[b, e] * phi_c[n, e] + b_c  =  ((psi_c * w_c) @ phi_c^T)[b, n] + b_c

        features psi (C, B, E), embedding phi (C, N, E) -> (C, B, N). The (C, B, N, E) product is
        never formed: the cost is that of one (C, B, E) x (C, E, N) matmul.
        """
        scaled = features * self.out.weight.transpose(1, 2)  # (C, B, E) * (C, 1, E)
        return torch.baddbmm(self.out.bias, scaled, embedding.transpose(1, 2))

    def merge_per_row(self, features, embedding):
        """Hadamard merge and output layer, for fractions of each row's own:

            Z_c[b, n] = sum_e w_c[e] * psi_c[b, e] * phi_c[b, n, e] + b_c

        features psi (C, B, E), embedding phi (C, B, N, E) -> (C, B, N).
        """
        scaled = features * self.out.weight.transpose(1, 2)  # (C, B, E) * (C, 1, E)
        return (embedding * scaled.unsqueeze(2)).sum(-1) + self.out.bias

    def forward(self, obs, action, taus, index=None):
        """Z_c(s_b, a_b, tau) of every critic c and row b: obs (B, S), action (B, A) -> (C, B, N) at

            taus (N,)                           shared by all rows;
            taus (P,), index (B, N) into taus   row b at taus[index[b]]: Z at all P fractions is one
                                                matmul, of which each row keeps its N;
            taus (B, N)                         each row its own (B x N embeddings).
        """
        x = torch.cat([obs, action], dim=-1)
        members = self.out.weight.shape[0]  # C, or fewer in a frozen_view(members=...)
        features = self.features(x.expand(members, *x.shape))  # (C, B, E)
        cosines = cosine_features(taus, self.n_cosines)  # (N, n_cosines) or (B, N, n_cosines)
        if taus.dim() == 2:
            flat = cosines.flatten(0, 1)  # (B * N, n_cosines)
            embedding = self.fraction_embedding(flat.expand(members, *flat.shape))  # (C, B * N, E)
            return self.merge_per_row(features, embedding.unflatten(1, taus.shape))
        embedding = self.fraction_embedding(cosines.expand(members, *cosines.shape))  # (C, N, E)
        quantiles = self.merge(features, embedding)  # (C, B, N), or (C, B, P) at a pool
        return quantiles if index is None else quantiles.gather(-1, index.expand(members, *index.shape))


class Actor(nn.Module):
    """Deterministic policy into the normalised action box [-1, 1]^A."""

    def __init__(self, obs_dim, act_dim, hidden_dim, activation=nn.Tanh):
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
# Environment, replay buffer, evaluation, outputs
# ---------------------------------------------------------------------------------------------


NOISE_FLAGS = ("reward_noise", "action_noise", "sticky_actions", "obs_noise")  # make_env's stochastic-task flags


class SeededNoise(gym.Wrapper):
    """A wrapper with its own random stream, reseeded from the seed of every seeded reset (the stream
    number keeps the four wrappers' draws apart): the same seed gives the same noise."""

    STREAM = 0

    def __init__(self, env, scale: float):
        super().__init__(env)
        self.scale = scale
        self.rng = np.random.default_rng([0, self.STREAM])

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng([seed, self.STREAM])
        return self.env.reset(seed=seed, options=options)


class RewardNoise(SeededNoise):
    """--reward-noise SIGMA: r + N(0, SIGMA^2); transitions unchanged, the return's variance grows."""

    STREAM = 1

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, float(reward) + self.scale * self.rng.standard_normal(), terminated, truncated, info


class ActionNoise(SeededNoise):
    """--action-noise SIGMA: the executed action is a + N(0, SIGMA^2) in the normalised box [-1, 1],
    clipped to it, then mapped to the environment's box."""

    STREAM = 2

    def step(self, action):
        low, high = self.env.action_space.low, self.env.action_space.high
        unit = 2 * (np.asarray(action, dtype=np.float64) - low) / (high - low) - 1
        unit = np.clip(unit + self.scale * self.rng.standard_normal(unit.shape), -1.0, 1.0)
        return self.env.step((low + (unit + 1) / 2 * (high - low)).astype(self.env.action_space.dtype))


class StickyActions(SeededNoise):
    """--sticky-actions P: with probability P the previous step's action is executed again instead of a
    (never at an episode's first step), as Machado et al. 2018's sticky actions for the ALE."""

    STREAM = 3

    def reset(self, *, seed=None, options=None):
        self.previous = None
        return super().reset(seed=seed, options=options)

    def step(self, action):
        if self.previous is not None and self.rng.random() < self.scale:
            action = self.previous
        self.previous = np.array(action, copy=True)
        return self.env.step(action)


class ObservationNoise(SeededNoise):
    """--obs-noise SIGMA: the agent sees s + N(0, SIGMA^2) (after reset and every step); the task's
    state is unchanged."""

    STREAM = 4

    def noisy(self, obs):
        return (obs + self.scale * self.rng.standard_normal(obs.shape)).astype(obs.dtype)

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return self.noisy(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.noisy(obs), reward, terminated, truncated, info


def make_stochastic(env: gym.Env, reward_noise=0.0, action_noise=0.0, sticky_actions=0.0, obs_noise=0.0) -> gym.Env:
    """The task with the noises that are not 0: sticky actions decide which action is executed,
    action noise then perturbs it (StickyActions outside ActionNoise); reward and observation noise
    act on what comes back."""
    if action_noise > 0:
        env = ActionNoise(env, action_noise)
    if sticky_actions > 0:
        env = StickyActions(env, sticky_actions)
    if reward_noise > 0:
        env = RewardNoise(env, reward_noise)
    if obs_noise > 0:
        env = ObservationNoise(env, obs_noise)
    return env


def make_env(env_id: str, render_mode: Optional[str] = None, **noise) -> gym.Env:
    """gym.make with the Bullet ids registered; a user mistake becomes a UserError. render_mode goes
    to gym.make (algos/evaluate.py --video records with "rgb_array"); noise, the NOISE_FLAGS' values,
    makes the task stochastic (make_stochastic)."""
    try:
        import pybullet_envs_gymnasium  # noqa: F401  (registers HopperBulletEnv-v0 and friends)
    except ImportError:  # only the Bullet tasks need it (a GPU image may lack pybullet)
        bullet_missing = True
    else:
        bullet_missing = False
    try:
        # only when asked: a custom env class need not take render_mode
        env = gym.make(env_id, **({"render_mode": render_mode} if render_mode else {}))
    except (gym.error.Error, ImportError, ValueError) as e:
        hint = " (pybullet_envs_gymnasium is not installed)" if bullet_missing and "Bullet" in env_id else ""
        raise UserError(f"unknown environment {env_id!r}{hint}: {e}") from None
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        env.close()
        raise UserError(f"environment {env_id!r} has a {type(space).__name__} action space; this script needs a Box")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        env.close()
        raise UserError(f"environment {env_id!r} has an unbounded action space; a tanh policy needs finite bounds")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        env.close()
        raise UserError(f"environment {env_id!r} needs a flat Box observation space, got {env.observation_space}")
    return gym.wrappers.RecordEpisodeStatistics(make_stochastic(env, **noise))


class ReplayBuffer:
    """Transitions (s, a, r, s', terminated) on the training device, sampled uniformly.

    Each transition is one row [s, a, r, s', terminated] of one tensor: adding it is one copy (on
    CUDA from pinned memory, without waiting for the GPU), sampling one gather.
    """

    FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated")

    def __init__(self, capacity, obs_dim, act_dim, device):
        self.capacity, self.size, self.ptr = capacity, 0, 0
        self.widths = [obs_dim, act_dim, 1, obs_dim, 1]  # the FIELDS' columns
        self.data = torch.zeros(capacity, sum(self.widths), device=device)
        self.pinned = self.data.device.type == "cuda"

    def add(self, obs, action, reward, next_obs, terminated):
        row = torch.from_numpy(np.concatenate([obs, action, [reward], next_obs, [terminated]], dtype=np.float32))
        # a pinned copy per row: the caching host allocator reuses it only once the GPU has read it
        self.data[self.ptr].copy_(row.pin_memory() if self.pinned else row, non_blocking=True)
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def fields(self, rows):
        """(obs, actions, rewards, next_obs, terminated) of rows (B, width): (B, S), (B, A), (B,), (B, S), (B,)."""
        obs, actions, rewards, next_obs, terminated = rows.split(self.widths, dim=-1)
        return obs, actions, rewards.squeeze(-1), next_obs, terminated.squeeze(-1)

    def state_dict(self):
        # the filled rows as one CPU copy: torch.save of a slice writes its whole storage (the capacity),
        # and a copy on the GPU would hold a second buffer there while it is saved; the fields are
        # views of that one copy, whose storage torch.save writes once
        filled = self.fields(self.data[: self.size].to("cpu", copy=True))
        return {"ptr": self.ptr, "size": self.size, **dict(zip(self.FIELDS, filled))}

    def load_state_dict(self, state):
        self.ptr, self.size = state["ptr"], state["size"]
        columns = [state[key].reshape(self.size, -1) for key in self.FIELDS]
        self.data[: self.size] = torch.cat(columns, dim=-1).to(self.data.device)

    def sample(self, batch_size):
        idx = torch.randint(self.size, (batch_size,), device=self.data.device)
        return self.fields(self.data[idx])


def to_env_action(action: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
    """Map a normalised action in [-1, 1]^A to the environment's box."""
    return space.low + (action + 1.0) * 0.5 * (space.high - space.low)


def check_renders(env: gym.Env, env_id: str):
    """--capture-video needs frames: a task that cannot render (classic control without pygame)
    stops the run now, with one line, not at its first evaluation."""
    try:
        env.reset()
        env.render()
    except gym.error.DependencyNotInstalled as e:
        env.close()
        raise UserError(f"--capture-video: {env_id} cannot render frames ({str(e).splitlines()[0]})") from None


def evaluate(actor, env, episodes, device):
    """Mean and std of the return of `episodes` deterministic episodes."""
    returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        done, total = False, 0.0
        while not done:
            with torch.no_grad():
                action = actor.act(torch.as_tensor(obs, dtype=torch.float32, device=device)).cpu().numpy()
            obs, reward, terminated, truncated, _ = env.step(to_env_action(action, env.action_space))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns)), float(np.std(returns))


# TRY NOT TO MODIFY (plumbing of the calibration measure; what is compared is in the header and in
# train()'s critic_distribution and target_policy)
CALIBRATION_DISCOUNT_FLOOR = 1e-3  # the rollouts stop when gamma^t falls below it
CALIBRATION_MAX_STEPS = 10_000  # and after at most this many steps (gamma = 1)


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
    """Steps until gamma^t < CALIBRATION_DISCOUNT_FLOOR (at most CALIBRATION_MAX_STEPS)."""
    if gamma >= 1.0:
        return CALIBRATION_MAX_STEPS
    if gamma <= 0.0:
        return 1
    return min(CALIBRATION_MAX_STEPS, math.ceil(math.log(CALIBRATION_DISCOUNT_FLOOR) / math.log(gamma)))


def reseed_noise(env: gym.Env, seed):
    """Give the environment's own generator and every stochastic-task wrapper of env a stream of its
    own from `seed` (a list of ints), after the reset that drew s0: rollouts from one reset seed (one
    s0) then draw independent transitions, rewards and noise."""
    env.unwrapped.np_random = np.random.default_rng([*seed, 99])
    while isinstance(env, gym.Wrapper):
        if isinstance(env, SeededNoise):
            env.rng = np.random.default_rng([*seed, env.STREAM])
        env = env.env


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


def maybe_compile(fn, enabled: bool, cuda_graphs: bool = False):
    """torch.compile(fn) if enabled, with mode="reduce-overhead" (CUDA graphs: the whole function one
    launch) when cuda_graphs; should compiling fail (no C++ compiler, say), fn itself, with a warning."""
    if not enabled:
        return fn
    import torch._inductor.config  # here, not at the top: --help and a bad flag need no compiler (1-2 s)

    # on the CPU inductor's exp-based tanh runs 2x its default one (213 against 430 us for 2 x 256 x 256
    # floats on this project's AVX2 machine), within 2e-7 of torch.tanh; it changes no GPU code
    torch._inductor.config.cpp.use_decompose_tanh = True
    # dynamo says, once a run, that it ignores the optimisers' profiler hooks: nothing to act on
    logging.getLogger("torch._dynamo.variables.ctx_manager").setLevel(logging.ERROR)
    compiled = torch.compile(fn, dynamic=False, mode="reduce-overhead" if cuda_graphs else None)

    def call(*args):
        nonlocal compiled
        try:
            return compiled(*args)
        except Exception as e:  # a failure of fn itself raises again from the eager call below
            if compiled is fn:
                raise
            print(f"warning: --compile failed ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                  "running without it", file=sys.stderr)
            compiled = fn
            return fn(*args)

    return call


# ---------------------------------------------------------------------------------------------
# Plumbing (TRY NOT TO MODIFY): checkpoints, random states, flags, the run folder
# ---------------------------------------------------------------------------------------------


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


class NonFiniteFlag:
    """The first step whose losses were not all finite, kept on the training device: recording costs
    no host-device synchronisation; `check` reads it (at logging, evaluation and checkpoint steps)."""

    def __init__(self, device):
        self.step = torch.zeros((), dtype=torch.int64, device=device)  # 0: none so far

    def record(self, step: int, *losses):
        finite = torch.stack([loss.float() for loss in losses]).isfinite().all()
        self.step = torch.where(finite | (self.step > 0), self.step, step)

    def check(self):
        """Stop the run (FloatingPointError, exit status 1) if a loss was ever non-finite."""
        step = int(self.step)
        if step:
            raise FloatingPointError(f"non-finite loss at step {step}")


def start_tracking(args: Args, algo: str, run_dir: str):
    """--track: a Weights & Biases run that mirrors every TensorBoard scalar (sync_tensorboard, so it
    must start before the SummaryWriter); wandb, an optional dependency, is imported only with --track."""
    import wandb

    return wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                      config={**asdict(args), "algo": algo}, name=os.path.basename(run_dir), dir=run_dir,
                      save_code=True)


def track_new_videos(tracker, video_dir: str, logged: set):
    """--track with --capture-video: send the MP4s RecordVideo has finished since the last call."""
    import wandb

    for name in sorted(os.listdir(video_dir)) if os.path.isdir(video_dir) else []:
        if name.endswith(".mp4") and name not in logged:
            tracker.log({"videos/eval": wandb.Video(os.path.join(video_dir, name), format="mp4")})
            logged.add(name)


def risk_parameter(args: Args) -> Optional[float]:
    """eta of --risk: --risk-param, else the distortion's default (None when neutral)."""
    return args.risk_param if args.risk_param is not None else RISK_PARAMS.get(args.risk)


def check_args(args: Args):
    positive = ["n_quantiles", "total_timesteps", "buffer_size", "batch_size", "hidden_dim", "n_critics",
                "embedding_dim", "n_cosines", "eval_freq", "eval_episodes", "log_freq", "checkpoint_freq", "video_freq"]
    for name in positive:
        if getattr(args, name) < 1:
            raise UserError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.learning_starts < 0 or args.threads < 0 or args.calibration_episodes < 0:
        raise UserError("--learning-starts, --threads and --calibration-episodes must not be negative")
    for name in ["n_target_quantiles", "n_policy_quantiles"]:
        if getattr(args, name) < 0:
            raise UserError(f"--{name.replace('_', '-')} must not be negative (0: as --n-quantiles), got {getattr(args, name)}")
    if not 0.0 <= args.gamma <= 1.0:
        raise UserError(f"--gamma must lie in [0, 1], got {args.gamma}")
    if not 0.0 < args.tau <= 1.0:
        raise UserError(f"--tau must lie in (0, 1], got {args.tau}")
    for name in ["learning_rate", "kappa"]:
        if not getattr(args, name) > 0:
            raise UserError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.policy_delay < 1:
        raise UserError(f"--policy-delay must be at least 1, got {args.policy_delay}")
    for name in ["exploration_noise", "policy_noise", "noise_clip"]:
        if getattr(args, name) < 0:
            raise UserError(f"--{name.replace('_', '-')} must not be negative, got {getattr(args, name)}")
    parse_tau_sampling(args.tau_sampling)
    parse_tau_sampling(args.tau_sampling_target, "--tau-sampling-target")
    if args.fraction_pool < 1:
        raise UserError(f"--fraction-pool must be at least 1, got {args.fraction_pool}")
    for name in NOISE_FLAGS:
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= 0):
            raise UserError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {value}")
    if args.sticky_actions >= 1:
        raise UserError(f"--sticky-actions is a probability in [0, 1), got {args.sticky_actions}")
    if args.risk not in ("neutral", *RISK_PARAMS):  # checked here, not by tyro: one line, not a box
        raise UserError(f"unknown --risk {args.risk!r}: choose neutral, cvar, wang, cpw or power")
    if args.risk == "neutral" and args.risk_param is not None:
        raise UserError("--risk-param needs a distortion: --risk cvar, wang, cpw or power")
    eta = risk_parameter(args)
    if eta is not None and not math.isfinite(eta):
        raise UserError(f"--risk-param must be a finite number, got {eta}")
    if args.risk == "cvar" and not 0 < eta <= 1:
        raise UserError(f"--risk cvar needs --risk-param in (0, 1] (the share of the lower tail), got {eta}")
    if args.risk == "cpw" and not CPW_MIN <= eta <= 10:
        raise UserError(f"--risk cpw needs --risk-param in [{CPW_MIN}, 10] (below {CPW_MIN} its beta is not increasing), got {eta}")
    if args.track:  # before the run folder exists: a missing optional dependency leaves nothing behind
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise UserError("--track needs wandb, an optional dependency: pip install -r requirements-track.txt") from None
    if args.resume and not args.run_name:
        raise UserError("--resume needs --run-name: the folder to continue")


def open_run_dir(args: Args, algo: str) -> str:
    # the stochastic task and the risk setting, when not the defaults: __rnoise1__sticky0.25__cvar0.25
    short = {"reward_noise": "rnoise", "action_noise": "anoise", "sticky_actions": "sticky", "obs_noise": "onoise"}
    parts = [f"{short[name]}{getattr(args, name):g}" for name in NOISE_FLAGS if getattr(args, name)]
    parts += [f"{flag}-{value.replace(':', '')}" for flag, value in [("tau", args.tau_sampling), ("tautarget", args.tau_sampling_target)]
              if value != "uniform"]
    parts += [] if args.risk == "neutral" else [f"{args.risk}{risk_parameter(args):g}"]
    setting = "".join(f"__{part}" for part in parts)
    name = args.run_name or f"{args.env.replace(':', '_').replace('/', '_')}__{algo}__N{args.n_quantiles}__s{args.seed}{setting}__{int(time.time())}"
    run_dir = os.path.join(args.output_dir, name)
    try:
        os.makedirs(run_dir, exist_ok=True)
        probe = os.path.join(run_dir, ".write_test")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as e:
        raise UserError(f"cannot write the output folder {run_dir!r}: {e.strerror}") from None
    return run_dir


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------


def train(args: Args) -> dict:
    """One whole run. Returns the final evaluation and where the outputs are."""
    algo = os.path.basename(__file__)[: -len(".py")]
    check_args(args)
    run_dir = open_run_dir(args, algo)  # first: a Bullet env prints a banner on stderr, before any later error
    try:
        noise = {name: getattr(args, name) for name in NOISE_FLAGS}
        env = make_env(args.env, **noise)
        # --capture-video: the evaluation environment also renders frames; its episodes are the same
        eval_env = make_env(args.env, render_mode="rgb_array" if args.capture_video else None, **noise)
        if args.capture_video:
            check_renders(eval_env, args.env)
    except UserError:
        with contextlib.suppress(OSError):  # the fresh folder is empty: a rejected run leaves none
            os.rmdir(run_dir)
        raise

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")

    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    actor = Actor(obs_dim, act_dim, args.hidden_dim).to(device)
    actor_target = Actor(obs_dim, act_dim, args.hidden_dim).to(device)
    actor_target.load_state_dict(actor.state_dict())
    actor_target.requires_grad_(False)
    critic = ImplicitQuantileCritics(obs_dim, act_dim, args.hidden_dim, args.embedding_dim, args.n_cosines,
                                     args.n_critics).to(device)
    critic_target = ImplicitQuantileCritics(obs_dim, act_dim, args.hidden_dim, args.embedding_dim, args.n_cosines,
                                            args.n_critics).to(device)
    critic_target.load_state_dict(critic.state_dict())
    critic_target.requires_grad_(False)
    capturable = device.type == "cuda"  # optimiser state on the GPU: no sync per step, and CUDA graphs capture it
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, capturable=capturable)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, capturable=capturable)
    n_target_quantiles = args.n_target_quantiles or args.n_quantiles  # N'
    n_policy_quantiles = args.n_policy_quantiles or args.n_quantiles  # K

    # --tau-sampling's distributions of the training and the target fractions (None: uniform)
    train_sampler = fraction_sampler(args.tau_sampling, args.seed, device)
    # the same seed: clustered:K for both reads the target at the K points the critic is trained at
    target_sampler = fraction_sampler(args.tau_sampling_target, args.seed, device)

    def fractions(n, sampler=None):  # (taus, index) of a fresh draw for one critic pass over a batch (--fraction-sampling)
        return draw_fractions(args.fraction_sampling, args.batch_size, n, args.fraction_pool, device, sampler)

    def policy_fractions(n):  # the actor's: beta(tau) of a fresh draw (--risk; neutral: tau itself)
        taus, index = fractions(n)
        return distortion(taus, args.risk, risk_param), index
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)
    risk_param = risk_parameter(args)  # eta of --risk (None when neutral)

    modules = {"actor": actor, "critic": critic, "critic_target": critic_target,
               "actor_opt": actor_opt, "critic_opt": critic_opt, "rb": rb}
    modules["actor_target"] = actor_target

    # TRY NOT TO MODIFY (plumbing): checkpoint and resume of everything in `modules`
    def save_checkpoint(step, elapsed):
        state = {key: m.state_dict() for key, m in modules.items()}
        save_atomic({**state, "step": step, "elapsed": elapsed, "rng": rng_state(device)}, ckpt_path)

    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    start_step, elapsed = 0, 0.0
    summary_path = os.path.join(run_dir, "summary.json")
    if args.resume and os.path.exists(summary_path):
        with open(summary_path) as f:
            return json.load(f)  # finished already: nothing to do
    if args.resume and os.path.exists(ckpt_path):
        ckpt = load_checkpoint(ckpt_path)
        for key, m in modules.items():
            m.load_state_dict(ckpt[key])
        start_step, elapsed = ckpt["step"], ckpt["elapsed"]
        set_rng_state(ckpt["rng"], device)

    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump({**asdict(args), "risk_param": risk_param, "algo": algo, "device": str(device)}, f, indent=2)
    tracker = start_tracking(args, algo, run_dir) if args.track else None
    tracked_videos = set()
    # purge_step hides TensorBoard events a killed run wrote after its checkpoint
    writer = SummaryWriter(run_dir, purge_step=start_step + 1 if start_step else None)
    eval_file, eval_csv, kept_rows = open_resumed_csv(os.path.join(run_dir, "eval.csv"),
                                                      ["step", "mean_return", "std_return", "wall_time"], start_step)

    # The update: three plain functions of the method, compiled whole under --compile (on a GPU as
    # CUDA graphs). The batch is sampled outside them; they return device tensors, read only to log.
    # The loss's pairwise (C, B, N, M) terms are compiled on their own and called from the update as
    # one opaque op: inlined into its graph, inductor fused the target's computation into their loop
    # (td3_iqn at N = 100: 17 against 45 steps/s).
    huber_terms = (torch.compiler.disable(maybe_compile(quantile_huber_terms, True), recursive=False)
                   if args.compile else quantile_huber_terms)
    online_params = list(critic.parameters()) + list(actor.parameters())
    target_params = list(critic_target.parameters()) + list(actor_target.parameters())
    first_critic = frozen_view(critic, members=1)

    def update_critic(obs, actions, rewards, next_obs, terminated):
        """One Adam step of the critics on the quantile Huber loss -> (loss, mean predicted quantile)."""
        with torch.no_grad():
            noise = (torch.randn_like(actions) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
            next_actions = (actor_target(next_obs) + noise).clamp(-1.0, 1.0)
            # N' fresh fractions per row, independent of the prediction's; the same for both critics
            next_quantiles = critic_target(next_obs, next_actions, *fractions(n_target_quantiles, target_sampler))  # (C, B, N')
            next_atoms = lower_critic_atoms(next_quantiles, next_quantiles.mean(-1))
            target = bellman_target(rewards, terminated, next_atoms, args.gamma)
        taus, index = fractions(args.n_quantiles, train_sampler)
        quantiles = critic(obs, actions, taus, index)  # (C, B, N)
        # the sum over critics of each critic's loss: the function averages over its leading dims
        critic_loss = quantile_huber_loss(quantiles, target, row_fractions(taus, index), args.kappa, huber_terms) * args.n_critics
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_opt.step()
        return critic_loss.detach(), quantiles.detach().mean()

    def update_actor(obs):
        """One Adam step of the actor on -Q_beta,1(s, pi(s)), the first critic's (distorted) mean -> the actor loss."""
        # the first critic only, as a constant of the actor's loss: its frozen view, no weight gradients
        actor_loss = -first_critic(obs, actor(obs), *policy_fractions(n_policy_quantiles)).mean()  # Q_beta
        actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_opt.step()
        return actor_loss.detach()

    @torch.no_grad()
    def update_target():
        """Polyak averaging theta' <- theta' + tau (theta - theta') of critics and actor, one fused op."""
        torch._foreach_lerp_(target_params, online_params, args.tau)

    # TRY NOT TO MODIFY (plumbing): compiling, the non-finite check, logging
    cuda_graphs = args.compile and device.type == "cuda"
    update_critic, update_actor, update_target = (maybe_compile(fn, args.compile, cuda_graphs)
                                                  for fn in (update_critic, update_actor, update_target))
    nonfinite = NonFiniteFlag(device)
    actor_loss = None  # until the first delayed actor update

    def update(step):
        nonlocal actor_loss
        batch = rb.sample(args.batch_size)
        if cuda_graphs:  # the graphs' outputs of the last step are read by now: their memory may be reused
            torch.compiler.cudagraph_mark_step_begin()
        critic_loss, q_mean = update_critic(*batch)
        if step % args.policy_delay == 0:
            actor_loss = update_actor(batch[0]).clone()  # kept for logging: a CUDA graph's output lives one step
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

    calibration_taus = (2 * torch.arange(100, device=device) + 1) / 200  # a fixed grid of fractions

    @torch.no_grad()
    def critic_distribution(obs, action):
        """The critic's Z(s, a) for one (s, a): its quantiles at the fractions (2i + 1) / 200 (of the
        critic with the lower Q), each of probability 1/100 -> (atoms (100,), weights (100,), Q), numpy."""
        quantiles = critic(obs.unsqueeze(0), action.unsqueeze(0), calibration_taus)[:, 0]  # (C, 100)
        lower = quantiles.mean(-1).argmin()
        atoms = quantiles[lower].cpu().numpy()
        return atoms, np.full(len(atoms), 1 / len(atoms)), float(atoms.mean())

    def target_policy(obs):
        """The policy the Bellman target describes: the actor plus clipped target-policy smoothing
        noise -> (action, 0: no entropy term)."""
        noise = (torch.randn(act_dim, device=device) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
        return (actor(obs) + noise).clamp(-1.0, 1.0), 0.0

    # TRY NOT TO MODIFY (plumbing): the calibration measure at each evaluation (see the header)
    calibration_env = make_env(args.env, **noise) if args.calibration_episodes else None
    calibration_rng = np.random.default_rng([args.seed, 7, start_step])  # its own stream: s0's seeds
    calibration_file, calibration_csv, _ = (open_resumed_csv(os.path.join(run_dir, "calibration.csv"),
                                            ["step", "w1", "mean_error", "predicted_q", "return_mean", "return_std", "episodes"],
                                            start_step) if args.calibration_episodes else (None, None, None))

    def calibrate(step):
        reset_seed = int(calibration_rng.integers(2**31 - 1))
        obs, _ = calibration_env.reset(seed=reset_seed)
        obs = torch.as_tensor(obs, dtype=torch.float32, device=device)
        with torch.no_grad():
            first_action = actor.act(obs)
        atoms, weights, q = critic_distribution(obs, first_action)
        # the rollouts' torch draws come from a fork of the generator: the training stream is untouched
        with torch.random.fork_rng(devices=[torch.cuda.current_device()] if device.type == "cuda" else []):
            torch.manual_seed(reset_seed)
            returns = calibration_rollouts(calibration_env, first_action.cpu().numpy(), target_policy,
                                           args.calibration_episodes, reset_seed, args.gamma, device)
        w1 = wasserstein1(atoms, weights, returns, np.full(len(returns), 1 / len(returns)))
        calibration_csv.writerow([step, f"{w1:.4f}", f"{q - returns.mean():.4f}", f"{q:.4f}", f"{returns.mean():.4f}",
                                  f"{returns.std():.4f}", len(returns)])
        calibration_file.flush()
        writer.add_scalar("eval/calibration_w1", w1, step)
        writer.add_scalar("eval/calibration_mean_error", q - returns.mean(), step)
        fig = calibration_figure(atoms, weights, returns, step)
        fig.savefig(os.path.join(run_dir, "calibration.png"), dpi=100)
        writer.add_figure("eval/calibration", fig, step)  # closes the figure

    def save_model(path):
        def cpu(module):  # a model trained on a GPU loads on a machine without one
            return {k: v.detach().cpu() for k, v in module.state_dict().items()}

        save_atomic({
            "algo": algo, "env": args.env, "obs_dim": obs_dim, "act_dim": act_dim, "hidden_dim": args.hidden_dim,
            "n_quantiles": args.n_quantiles, "n_critics": args.n_critics,
            "embedding_dim": args.embedding_dim, "n_cosines": args.n_cosines,
            "action_low": env.action_space.low.tolist(), "action_high": env.action_space.high.tolist(),
            "actor": cpu(actor), "critic": cpu(critic),
        }, path)

    # a resumed run starts a new episode: the simulator's state is not in the checkpoint
    eval_env.reset(seed=args.seed + 10_000 + start_step)
    if args.capture_video:  # wrapped after the seeded reset: its episode k is the (k mod eval_episodes)-th of an evaluation
        every = args.eval_episodes * args.video_freq
        eval_env = gym.wrappers.RecordVideo(eval_env, os.path.join(run_dir, "videos"),
                                            episode_trigger=lambda episode: episode % every == 0)
    obs, _ = env.reset(seed=args.seed + start_step)
    last_eval = (float(kept_rows[-1][1]), float(kept_rows[-1][2])) if kept_rows else (float("nan"), float("nan"))
    start = time.time() - elapsed
    bar = tqdm(total=args.total_timesteps, initial=start_step, unit="step", dynamic_ncols=True,
               disable=not (args.progress and sys.stderr.isatty()))
    try:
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
                writer.add_scalar("charts/episodic_return", info["episode"]["r"], step)
                writer.add_scalar("charts/episodic_length", info["episode"]["l"], step)
                obs, _ = env.reset()

            if step > args.learning_starts:
                update(step)

            if step % args.eval_freq == 0 or step == args.total_timesteps:
                nonfinite.check()  # a non-finite update must not reach model.pt or the checkpoint
                if args.capture_video:
                    eval_env.name_prefix = f"eval-step{step}"  # RecordVideo names the file when the episode starts
                last_eval = evaluate(actor, eval_env, args.eval_episodes, device)
                eval_csv.writerow([step, f"{last_eval[0]:.4f}", f"{last_eval[1]:.4f}", f"{time.time() - start:.2f}"])
                eval_file.flush()
                writer.add_scalar("eval/mean_return", last_eval[0], step)
                writer.add_scalar("eval/std_return", last_eval[1], step)
                if args.calibration_episodes:
                    calibrate(step)
                save_model(os.path.join(run_dir, "model.pt"))
                if tracker is not None and args.capture_video:
                    track_new_videos(tracker, os.path.join(run_dir, "videos"), tracked_videos)
                bar.set_postfix(eval=f"{last_eval[0]:.1f}")
            if step % args.log_freq == 0:
                writer.add_scalar("charts/SPS", step / (time.time() - start), step)
            if step % args.checkpoint_freq == 0 and step < args.total_timesteps:
                nonfinite.check()  # a non-finite update must not reach model.pt or the checkpoint
                save_checkpoint(step, time.time() - start)
            bar.update(1)
    finally:
        bar.close()
        writer.close()
        eval_file.close()
        env.close()
        eval_env.close()  # RecordVideo writes its last video here
        if calibration_env is not None:
            calibration_env.close()
            calibration_file.close()
        if tracker is not None:
            if args.capture_video:
                track_new_videos(tracker, os.path.join(run_dir, "videos"), tracked_videos)
            tracker.finish()
    summary = {"final_mean_return": last_eval[0], "final_std_return": last_eval[1], "run_dir": run_dir,
               "steps": args.total_timesteps, "wall_time": time.time() - start, "algo": algo, "env": args.env,
               "n_quantiles": args.n_quantiles, "seed": args.seed}
    with open(summary_path, "w") as f:
        json.dump(summary, f, indent=2)
    if os.path.exists(ckpt_path):
        os.remove(ckpt_path)  # finished: model.pt and the logs are what stays (a full buffer is GBs)
    return summary


def main():
    args = tyro.cli(Args)
    try:
        result = train(args)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except FloatingPointError as e:
        print(f"error: {e}; the outputs written so far are kept", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted: the outputs written so far are kept; --resume continues from the last checkpoint",
              file=sys.stderr)
        sys.exit(130)
    print(f"final evaluation: {result['final_mean_return']:.2f} +- {result['final_std_return']:.2f}; "
          f"outputs in {result['run_dir']}")


if __name__ == "__main__":
    main()
