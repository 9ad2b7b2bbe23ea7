"""TD3 with a fully parameterised quantile function critic (FQF: learned fractions), single file.

Method: Grün et al. 2022, "Invariance to Quantile Selection in Distributional Continuous Control";
critic: Yang et al. 2019 (FQF), on the quantile network of Dabney et al. 2018 (IQN); base
algorithm: Fujimoto et al. 2018 (TD3). Per twin critic, a fraction proposal network (FPN) proposes
N + 1 fractions 0 = tau_0 < ... < tau_N = 1 for each (s, a); the critic predicts the quantile values F^-1(tau_hat_i) at the midpoints tau_hat_i = (tau_i + tau_{i+1}) / 2;
Q(s, a) = sum_i (tau_{i+1} - tau_i) F^-1(tau_hat_i). The FPN follows the 1-Wasserstein gradient.

    python algos/td3_fqf.py --env HopperBulletEnv-v0 --n-quantiles 7

Choices the paper leaves open, and ours (one line of why each):
- Twin-critic target: per sample, the critic whose FQF Q is lower supplies all target atoms (its N
  quantile values): the distributional clipped double-Q, so the target stays one distribution.
- Target fractions: `--target-fractions next` (default), each target critic at the fractions its
  (online) FPN proposes for (s', a'), those of the state-action its atoms describe; `shared`, FQF's
  Algorithm 1: at the online critic's own tau_hat of (s, a), both target critics read at critic c's
  fractions and the lower Q of the two there supplying c's atoms (clipped double-Q, per critic).
- Target atoms: `--target-atom-weights width` (default) weights atom j by tau'_{j+1} - tau'_j;
  `equal` (1/N, FQF's paper's) biases the target over unequal fractions (target_weights.py in
  bench/experiments); DSAC's code does too (`next_presum_tau`). Evidence: docs/results/horizon.md.
- Critic loss: each critic's quantile Huber loss at its own tau_hat (detached: the FPN learns from
  the W1 gradient alone), summed over the critics (as SB3 sums the two MSE losses).
- FPN loss: sum_i dW1/dtau_i * tau_i over the inner fractions (F^-1 detached) minus 0.05 times the
  proposal's entropy, summed over the critics; the F^-1 values are those before the step.
- Proposal floor: p = 0.999 softmax + 0.001 / N, cumulated in float64, ends set to 0 and 1:
  strictly increasing fractions for any logits (a plain softmax underflows to 0 at large gaps).
- FPN start: weights 0.01 x nn.Linear's, bias 0 (the common FQF code): nearly equal fractions.
- Actor: maximise the first critic's FQF Q, as TD3, at proposed fractions held constant (detached).
- Quantile network (IQN's): psi(s, a) = tanh(L2(tanh(L1([s, a])))), L2 of width E = 256 (the
  paper's 3136 is the Atari conv-feature size), phi(tau) = ReLU(W cos(pi i tau) + b), i < 64,
  merged by a Hadamard product right before the last layer (E -> 1): only the embedding and that
  layer run per fraction, in four forward passes an update (target, loss, inner fractions, actor; TD3's actor every 2nd step),
  about five passes' cost with the loss's weight gradient (docs/speed.md): FQF's cost.
  `--merge-hidden-dim H`: IQN's own order, a ReLU layer of H units between merge and output.
- Hidden width 256 (the paper's 265: a typo); tanh (the paper's table: every variant but TD3-QR);
  one learning rate (paper: 2e-4) for critic and actor, as SB3; the FPN: RMSprop (alpha 0.95,
  eps 1e-5, lr 2e-6), the paper's (torch adds eps outside the root). Critic updated every step;
  actor and both targets (polyak 0.005) every 2nd; target policy noise 0.2 clipped at 0.5;
  exploration noise 0.1 (normalised box): TD3's values, kept by SB3.
- learning_starts 5000 uniform random steps (CleanRL's; SB3's 100 overfits a few transitions);
  default N = 25, between the paper's 7 and 51 (its main result: N barely matters).
- A time-limit end (truncated) bootstraps from the real final observation; only terminated stops it.
- --risk: Q_beta exact for the staircase at the proposed fractions, w_i = G(tau_{i+1}) - G(tau_i);
  the FPN keeps minimising W1. Calibration: the staircase, atom i of probability tau_{i+1} - tau_i.
Evaluation, calibration, stochastic tasks, risk, video, W&B, resume: docs/features.md (utils/).
"""

import math
from dataclasses import dataclass
from functools import partial
from typing import Literal, Optional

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
    learning_rate: float = 2e-4
    """Adam learning rate of critic and actor (the paper's TD3-FQF value)"""
    fpn_learning_rate: float = 2e-6
    """RMSprop learning rate of the fraction proposal networks (the paper's TD3-FQF value)"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of actor and critic"""
    embedding_dim: int = 256
    """width E of the critic's second hidden layer, of the fraction embedding and of their product"""
    n_cosines: int = 64
    """cosines cos(pi * i * tau), i = 0..n_cosines-1, that embed a fraction"""
    merge_hidden_dim: int = 0
    """0: the linear output right after the Hadamard merge; H > 0: a ReLU layer of H units between merge and output, as IQN's own network"""
    n_critics: int = 2
    """number of critics (the paper uses 2)"""
    kappa: float = 1.0
    """threshold of the quantile Huber loss"""
    entropy_coef: float = 0.05
    """weight of the entropy of the proposed fractions in the FPN's loss (a bonus)"""
    target_fractions: Literal["next", "shared"] = "next"
    """where each target critic is read: next (at the fractions its FPN proposes for (s', a')) or shared (at
    the online critic's own tau_hat of (s, a), FQF's Algorithm 1)"""
    target_atom_weights: Literal["equal", "width"] = "width"
    """weight of each target atom in the loss: width (its step's width tau'_{j+1} - tau'_j, the target critic's
    staircase: an unbiased target mean) or equal (1/N, the published FQF; under SAC on Hopper its critic ran away)"""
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
    checks.at_least_one(args, "n_quantiles", "buffer_size", "batch_size", "hidden_dim", "n_critics", "policy_delay", "embedding_dim",
                        "n_cosines")
    checks.not_negative(args, "learning_starts", "exploration_noise", "policy_noise", "noise_clip", "entropy_coef", "merge_hidden_dim")
    checks.positive(args, "learning_rate", "kappa", "fpn_learning_rate")
    checks.check_discount(args)


# ---------------------------------------------------------------------------------------------
# The math of the method
# ---------------------------------------------------------------------------------------------


FRACTION_FLOOR = 1e-3  # share of the uniform proposal mixed into the FPN's softmax


def propose_fractions(logits: torch.Tensor):
    """The FPN's fractions from its logits (..., N): a softmax, floored, and its cumulative sum.

        p = (1 - eps) * softmax(logits) + eps / N,  eps = FRACTION_FLOOR   (every p_i >= eps / N)
        tau_0 = 0,  tau_i = p_0 + ... + p_{i-1} (i = 1..N-1),  tau_N = 1
        H = -sum_i p_i log p_i   (the entropy of the proposal)

    -> taus (..., N+1), entropy (...). A plain softmax underflows to 0 for logit gaps beyond ~100,
    and a float32 cumsum drifts from 1 by up to N ulps; so the floor keeps every gap >= eps / N,
    the sum runs in float64 and the end points are set, not summed: 0 = tau_0 < tau_1 < ... <
    tau_N = 1 holds exactly in float32 for any logits (for N up to 10^4).
    """
    n = logits.shape[-1]
    probs = (1 - FRACTION_FLOOR) * torch.softmax(logits, dim=-1) + FRACTION_FLOOR / n
    entropy = -(probs * probs.log()).sum(-1)
    inner = probs[..., :-1].double().cumsum(-1).to(logits.dtype)
    zeros = torch.zeros_like(logits[..., :1])
    return torch.cat([zeros, inner, zeros + 1], dim=-1), entropy


def midpoint_fractions(taus: torch.Tensor) -> torch.Tensor:
    """tau_hat_i = (tau_i + tau_{i+1}) / 2, i = 0..N-1: taus (..., N+1) -> (..., N)."""
    return (taus[..., :-1] + taus[..., 1:]) / 2


def fraction_widths(taus: torch.Tensor) -> torch.Tensor:
    """The probability of each step of the staircase, tau_{i+1} - tau_i: taus (..., N+1) -> (..., N)."""
    return taus[..., 1:] - taus[..., :-1]


def fqf_q_value(taus: torch.Tensor, quantiles: torch.Tensor) -> torch.Tensor:
    """Q of the staircase quantile function, FQF's expectation:

        Q = sum_{i=0}^{N-1} (tau_{i+1} - tau_i) * F^-1(tau_hat_i)

    taus (B, N+1) from 0 to 1, quantiles (B, N) at the midpoints tau_hat -> (B,) (leading dims
    broadcast: (C, B, N+1), (C, B, N) -> (C, B)).
    """
    return (fraction_widths(taus) * quantiles).sum(-1)


def fraction_gradient(quantiles_at_taus: torch.Tensor, quantiles: torch.Tensor) -> torch.Tensor:
    """The 1-Wasserstein gradient of the staircase approximation for the inner fractions:

        dW1/dtau_i = 2 F^-1(tau_i) - F^-1(tau_hat_i) - F^-1(tau_hat_{i-1}),  i = 1..N-1

    quantiles_at_taus (B, N-1): F^-1 at tau_1..tau_{N-1}; quantiles (B, N): F^-1 at the midpoints
    -> (B, N-1) (leading dims broadcast). Detached: the quantile network gets no gradient from it.
    """
    return (2 * quantiles_at_taus - quantiles[..., 1:] - quantiles[..., :-1]).detach()


def fraction_loss(taus, w1_gradient, entropy, entropy_coef: float) -> torch.Tensor:
    """The FPN's loss: its gradient w.r.t. each inner fraction is dW1/dtau_i; the entropy is a bonus.

        L = mean over rows of ( sum_{i=1}^{N-1} [dW1/dtau_i] * tau_i  -  entropy_coef * H )

    taus (B, N+1), w1_gradient (B, N-1) (a constant), entropy (B,) -> scalar (leading dims are rows).
    """
    return ((w1_gradient.detach() * taus[..., 1:-1]).sum(-1) - entropy_coef * entropy).mean()


def cosine_features(taus: torch.Tensor, n_cosines: int) -> torch.Tensor:
    """The cosine basis of a fraction, IQN's embedding input: cos(pi * i * tau), i = 0..n_cosines-1.

    taus (...) -> (..., n_cosines).
    """
    i = torch.arange(n_cosines, device=taus.device, dtype=taus.dtype)
    return (taus.unsqueeze(-1) * (math.pi * i)).cos_()


def quantile_huber_terms(quantiles, target, taus, kappa: float, target_weights=None):
    """The value of `quantile_huber_loss` and its gradient w.r.t. the quantiles, in one pass:

        d loss / d theta_i = -sum_j w_j |tau_i - 1{u_ij < 0}| * clip(u_ij, -kappa, kappa) / (kappa * rows)

    with w_j = 1/M, or target_weights (..., M). quantiles (..., N), target (..., M), taus (..., N) with
    the same leading dims -> (scalar, (..., N)). Plain tensor code: under --compile, inductor fuses
    the pairwise (..., N, M) terms into one loop.
    """
    u = target.unsqueeze(-2) - quantiles.unsqueeze(-1)  # (..., N, M): u_ij = T_j - theta_i
    weight = torch.where(u < 0, 1 - taus.unsqueeze(-1), taus.unsqueeze(-1))  # |tau_i - 1{u_ij < 0}|
    clipped = u.clamp(-kappa, kappa)
    # clipped * (u - clipped / 2) is L_kappa(u): u^2/2 where |u| <= kappa, else kappa(|u| - kappa/2)
    weighted_clip = weight * clipped
    n_rows = quantiles.numel() // quantiles.shape[-1]
    if target_weights is None:  # 1/M, folded into the scale (today's numbers, bit for bit)
        scale = 1.0 / (kappa * u.shape[-1] * n_rows)
    else:
        weighted_clip = weighted_clip * target_weights.unsqueeze(-2)
        scale = 1.0 / (kappa * n_rows)
    loss = (weighted_clip * (u - 0.5 * clipped)).sum() * scale
    return loss, weighted_clip.sum(-1) * -scale


class _QuantileHuberLoss(torch.autograd.Function):
    # Autograd through the pairwise (B, N, M) tensors keeps several of them for the backward pass
    # (measured at B=256, N=M=100, two critics: 96 ms forward+backward); the gradient has a closed
    # form of size (B, N), computed in the same pass (28 ms; 2 ms under --compile).
    @staticmethod
    def forward(ctx, quantiles, target, taus, kappa, terms, target_weights):
        loss, grad_quantiles = terms(quantiles, target, taus, kappa, target_weights)
        ctx.save_for_backward(grad_quantiles)
        return loss

    @staticmethod
    def backward(ctx, grad_output):
        (grad_quantiles,) = ctx.saved_tensors
        return grad_output * grad_quantiles, None, None, None, None, None


def quantile_huber_loss(quantiles, target, taus, kappa: float = 1.0, terms=quantile_huber_terms,
                        target_weights=None) -> torch.Tensor:
    """Quantile Huber loss of predictions `quantiles` at fractions `taus` against target atoms.

        u_ij = T_j - theta_i
        rho_tau(u) = |tau - 1{u < 0}| * L_kappa(u) / kappa,
        L_kappa(u) = u^2 / 2 if |u| <= kappa else kappa * (|u| - kappa / 2)
        loss = mean over rows of  sum_i  sum_j  w_j rho_{tau_i}(u_ij),   w_j = 1/M (mean_j) by default

    quantiles (B, N) (or (..., B, N): every leading dimension counts as a row), taus broadcastable
    to quantiles' shape, target (B, M) broadcastable likewise; the target is never differentiated.
    target_weights (B, M), each row summing to 1 (FQF's `width`: the target distribution is then
    sum_j w_j delta(T_j)); None means 1/M. `terms` computes value and gradient
    (quantile_huber_terms, or its compiled form). Returns a scalar.
    """
    target = target.expand(*quantiles.shape[:-1], target.shape[-1])
    taus = taus.expand_as(quantiles)
    if target_weights is not None:
        target_weights = target_weights.expand_as(target).detach()
    return _QuantileHuberLoss.apply(quantiles, target.detach(), taus.detach(), float(kappa), terms, target_weights)


def lower_critic_atoms(quantiles: torch.Tensor, q_values: torch.Tensor) -> torch.Tensor:
    """Per sample, the atoms of the critic with the lowest Q: distributional clipped double-Q.

        k*(b) = argmin_k Q_k(b),  atoms(b) = Z_{k*(b)}(b)

    quantiles (C, B, N), q_values (C, B) -> (B, N).
    """
    best = q_values.argmin(dim=0)  # (B,)
    return quantiles[best, torch.arange(quantiles.shape[1], device=quantiles.device)]


def shared_target_atoms(next_quantiles: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
    """`--target-fractions shared` (FQF's Algorithm 1): online critic c's target atoms are read at c's
    own fractions of (s, a); of the target critics, the one whose Q at c's staircase is lower supplies them:

        Q'_kc = sum_i (tau_c,i+1 - tau_c,i) F'^-1_k(s', a', tau_hat_c,i),   k* = argmin_k Q'_kc
        atoms_c = F'^-1_k*(s', a', tau_hat_c)

    next_quantiles (C', B, C * N): target critic k at every online critic's tau_hat, critic c's in
    [c N, (c + 1) N); taus (C, B, N+1): the online critics' fractions -> (C, B, N).
    """
    critics, rows, n = taus.shape[0], taus.shape[1], taus.shape[2] - 1
    per_row = next_quantiles.reshape(-1, rows * critics, n)  # (C', B * C, N): row b * C + c
    row_taus = taus.transpose(0, 1).flatten(0, 1)  # (B * C, N+1): critic c's fractions of row b
    atoms = lower_critic_atoms(per_row, fqf_q_value(row_taus, per_row))  # (B * C, N)
    return atoms.view(rows, critics, n).transpose(0, 1)


def bellman_target(rewards, terminated, next_atoms, gamma: float):
    """Distributional Bellman target, one per target atom:

        T_j = r + gamma * (1 - terminated) * Z'_j

    rewards (B,), terminated (B,) in {0, 1}, next_atoms (B, M) (or (C, B, M): a target per
    critic) -> (B, M) (or (C, B, M)).
    Only `terminated` stops bootstrapping: a time-limit end bootstraps.
    """
    return rewards.unsqueeze(-1) + gamma * (1 - terminated.unsqueeze(-1)) * next_atoms


def risk_q_value(taus: torch.Tensor, quantiles: torch.Tensor, risk: str, eta: float) -> torch.Tensor:
    """Q_beta of the staircase at the proposed fractions (fqf_q_value when neutral):

        Q_beta = sum_{i=0}^{N-1} [G(tau_{i+1}) - G(tau_i)] * F^-1(tau_hat_i)

    taus (C, B, N+1) from 0 to 1, quantiles (C, B, N) at the midpoints -> (C, B).
    """
    return (staircase_weights(taus, risk, eta) * quantiles).sum(-1)


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------


class ImplicitQuantileCritics(nn.Module):
    """n_critics critics, each a quantile function F^-1_c(s, a, tau) at any fractions (IQN's network):

        psi_c(s, a) = tanh(L2_c(tanh(L1_c([s, a]))))            (C, B, E): state-action features
        phi_c(tau)  = ReLU(W_c cos(pi i tau) + b_c)             (C, B, K, E): fraction embedding
        F^-1_c(s, a, tau) = w_c . (psi_c(s, a) * phi_c(tau)) + b_c
        F^-1_c(s, a, tau) = w_c . ReLU(V_c (psi_c(s, a) * phi_c(tau)) + v_c) + b_c    with merge_hidden_dim H > 0
    """

    def __init__(self, obs_dim, act_dim, hidden_dim, embedding_dim, n_cosines, n_critics, activation=nn.Tanh,
                 merge_hidden_dim=0):
        super().__init__()
        self.n_critics, self.n_cosines = n_critics, n_cosines
        self.features = nn.Sequential(
            EnsembleLinear(n_critics, obs_dim + act_dim, hidden_dim),
            activation(),
            EnsembleLinear(n_critics, hidden_dim, embedding_dim),
            activation(),
        )
        self.fraction_embedding = nn.Sequential(EnsembleLinear(n_critics, n_cosines, embedding_dim), nn.ReLU(inplace=True))
        self.after_merge = (nn.Sequential(EnsembleLinear(n_critics, embedding_dim, merge_hidden_dim), nn.ReLU())
                            if merge_hidden_dim else None)
        self.out = EnsembleLinear(n_critics, merge_hidden_dim or embedding_dim, 1)

    def state_action_features(self, obs, action):
        """psi_c(s, a) of every critic: (B, obs), (B, act) -> (C, B, E)."""
        x = torch.cat([obs, action], dim=-1)
        members = self.out.weight.shape[0]  # C, or fewer in a frozen_view(members=...)
        return self.features(x.expand(members, *x.shape))

    def merge(self, features, embedding):
        """Hadamard merge and output layer, for fractions of each row's own:

            F^-1_c[b, k] = sum_e w_c[e] * psi_c[b, e] * phi_c[b, k, e] + b_c = phi_c[b, k] . (psi_c[b] * w_c) + b_c

        features psi (C, B, E), embedding phi (C, B, K, E) -> (C, B, K).
        """
        if self.after_merge is not None:
            return self.through_hidden(features.unsqueeze(2) * embedding)
        scaled = features * self.out.weight.transpose(1, 2)  # (C, B, E) * (C, 1, E)
        # a product and a sum, not einsum: its B x C matrix-vector products (bmm) took 1.4x as long
        return (embedding * scaled.unsqueeze(2)).sum(-1) + self.out.bias

    def through_hidden(self, merged):
        """The merge's layer and the output, merge_hidden_dim > 0:

            F^-1_c[b, k] = w_c . ReLU(V_c m_c[b, k] + v_c) + b_c,   m_c[b, k] = psi_c[b] * phi_c[b, k]

        merged m (C, B, K, E) -> (C, B, K): B x K x E x H multiply-adds per critic.
        """
        members, rows, k, width = merged.shape
        return self.out(self.after_merge(merged.reshape(members, rows * k, width))).view(members, rows, k)

    def forward(self, features, taus):
        """F^-1_c(s, a, tau) at K fractions per row: features (C, B, E), taus (C, B, K) -> (C, B, K).

        The embedding runs for all B x K fractions, B x K x n_cosines x E multiply-adds: FQF's cost.
        """
        cosines = cosine_features(taus, self.n_cosines).flatten(1, 2)  # (C, B * K, n_cosines)
        embedding = self.fraction_embedding(cosines).unflatten(1, taus.shape[1:])  # (C, B, K, E)
        return self.merge(features, embedding)


class FractionProposals(nn.Module):
    """One fraction proposal network per critic: a linear layer E -> N on the detached psi_c(s, a)."""

    def __init__(self, embedding_dim, n_quantiles, n_critics):
        super().__init__()
        self.logits = EnsembleLinear(n_critics, embedding_dim, n_quantiles)
        with torch.no_grad():  # start at (nearly) equal fractions, as the FQF code does
            self.logits.weight.mul_(0.01)
            self.logits.bias.zero_()

    def forward(self, features):
        """features (C, B, E) -> taus (C, B, N+1) and the proposals' entropy (C, B)."""
        return propose_fractions(self.logits(features.detach()))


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
# The calibration hooks (utils.calibration): the critic's Z(s, a), and the policy the target describes
# ---------------------------------------------------------------------------------------------


@torch.no_grad()
def critic_distribution(critic, fpn, obs, action):
    """The critic's Z(s, a) for one (s, a): the staircase at the fractions its FPN proposes (of the
    critic with the lower Q), atom i of probability tau_{i+1} - tau_i -> (atoms, weights, Q), numpy."""
    features = critic.state_action_features(obs.unsqueeze(0), action.unsqueeze(0))  # (C, 1, E)
    taus, _ = fpn(features)  # (C, 1, N+1)
    quantiles = critic(features, midpoint_fractions(taus))  # (C, 1, N)
    q = fqf_q_value(taus, quantiles)[:, 0]  # (C,)
    lower = q.argmin()
    return quantiles[lower, 0].cpu().numpy(), fraction_widths(taus)[lower, 0].cpu().numpy(), float(q[lower])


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
    critic_dims = (obs_dim, act_dim, args.hidden_dim, args.embedding_dim, args.n_cosines, args.n_critics)
    critic = ImplicitQuantileCritics(*critic_dims, merge_hidden_dim=args.merge_hidden_dim).to(device)
    critic_target = ImplicitQuantileCritics(*critic_dims, merge_hidden_dim=args.merge_hidden_dim).to(device)
    critic_target.load_state_dict(critic.state_dict())
    critic_target.requires_grad_(False)
    capturable = args.compile and device.type == "cuda"  # optimiser state on the GPU, for the CUDA graphs
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, capturable=capturable)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, capturable=capturable)
    fpn = FractionProposals(args.embedding_dim, args.n_quantiles, args.n_critics).to(device)
    fpn_opt = torch.optim.RMSprop(fpn.parameters(), lr=args.fpn_learning_rate, alpha=0.95, eps=1e-5, capturable=capturable)
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)

    start_step = run.resume(dict(actor=actor, critic=critic, critic_target=critic_target, actor_opt=actor_opt,
                                 critic_opt=critic_opt, rb=rb, actor_target=actor_target,
                                 fpn=fpn, fpn_opt=fpn_opt))
    run.model = dict(hidden_dim=args.hidden_dim, n_quantiles=args.n_quantiles, n_critics=args.n_critics,  # model.pt: what algos/evaluate.py rebuilds from
                     embedding_dim=args.embedding_dim, n_cosines=args.n_cosines,
                     merge_hidden_dim=args.merge_hidden_dim, actor=actor, critic=critic, fpn=fpn,
                     actor_target=actor_target, policy_noise=args.policy_noise, noise_clip=args.noise_clip)
    writer, nonfinite, risk_param = run.writer, run.nonfinite, run.risk_param

    # The update: three plain functions of the method, compiled whole under --compile (on a GPU each
    # one CUDA graph). The batch is sampled outside them; they return device tensors, read only to log.
    huber_terms = compiled_kernel(quantile_huber_terms, args.compile)
    online_params = list(critic.parameters()) + list(actor.parameters())
    target_params = list(critic_target.parameters()) + list(actor_target.parameters())
    first_critic, first_fpn = frozen_view(critic, members=1), frozen_view(fpn, members=1)
    width = args.target_atom_weights == "width"  # each target atom weighs its step's width (else 1/N)

    def update_critic(obs, actions, rewards, next_obs, terminated):
        """One step of the critics (Adam, quantile Huber loss) and of the FPNs (RMSprop, fraction loss)
        -> (critic loss, fraction loss, the inner fractions (C, B, N-1), logged values)."""
        features = critic.state_action_features(obs, actions)  # (C, B, E)
        taus, entropy = fpn(features)  # (C, B, N+1), (C, B); the FPN sees the features detached
        tau_hats = midpoint_fractions(taus).detach()
        with torch.no_grad():
            noise = (torch.randn_like(actions) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
            next_actions = (actor_target(next_obs) + noise).clamp(-1.0, 1.0)
            next_features = critic_target.state_action_features(next_obs, next_actions)  # (C, B, E)
            if args.target_fractions == "next":  # each target critic at the fractions its FPN proposes for (s', a')
                next_taus, _ = fpn(next_features)  # (C, B, N+1)
                next_quantiles = critic_target(next_features, midpoint_fractions(next_taus))  # (C, B, N)
                next_q = fqf_q_value(next_taus, next_quantiles)  # (C, B)
                next_atoms = lower_critic_atoms(next_quantiles, next_q)  # (B, N)
                next_widths = lower_critic_atoms(fraction_widths(next_taus), next_q) if width else None  # (B, N)
            else:  # `shared`: every target critic at each online critic's tau_hat of (s, a), all C N in one pass
                at_online = tau_hats.transpose(0, 1).flatten(1).expand(args.n_critics, -1, -1)  # (C, B, C * N)
                next_atoms = shared_target_atoms(critic_target(next_features, at_online), taus.detach())  # (C, B, N)
                next_widths = fraction_widths(taus.detach()) if width else None  # (C, B, N)
            target = bellman_target(rewards, terminated, next_atoms, args.gamma)
        quantiles = critic(features, tau_hats)  # (C, B, N)
        # the sum over critics of each critic's loss: the function averages over its leading dims
        critic_loss = quantile_huber_loss(quantiles, target, tau_hats, args.kappa, huber_terms, next_widths) * args.n_critics
        with torch.no_grad():  # F^-1 at the inner fractions: only the FPN's gradient needs them
            quantiles_at_taus = critic(features, taus[..., 1:-1])  # (C, B, N-1)
        w1_gradient = fraction_gradient(quantiles_at_taus, quantiles)
        frac_loss = fraction_loss(taus, w1_gradient, entropy, args.entropy_coef) * args.n_critics
        critic_opt.zero_grad(set_to_none=True)
        fpn_opt.zero_grad(set_to_none=True)
        # one backward pass: the critic's loss reaches only the critic, the fraction loss only the FPNs
        (critic_loss + frac_loss).backward()
        critic_opt.step()
        fpn_opt.step()
        taus = taus.detach()
        # what is logged: the mean Q, the proposals' entropy, and how far they moved from equal
        # fractions (total variation 1/2 sum_i |p_i - 1/N|)
        spread = 0.5 * (fraction_widths(taus) - 1 / args.n_quantiles).abs().sum(-1).mean()
        logged = (fqf_q_value(taus, quantiles.detach()).mean(), entropy.detach().mean(), spread)
        return critic_loss.detach(), frac_loss.detach(), taus[..., 1:-1], logged

    def update_actor(obs):
        """One Adam step of the actor on -Q_beta,1(s, pi(s)), the first critic's (distorted) mean -> the actor loss."""
        # the first critic only, as a constant of the actor's loss: its frozen view, no weight gradients
        pi_features = first_critic.state_action_features(obs, actor(obs))  # (1, B, E)
        with torch.no_grad():  # the fractions are constants of the actor's loss
            pi_taus, _ = first_fpn(pi_features)
        pi_quantiles = first_critic(pi_features, midpoint_fractions(pi_taus))  # (1, B, N)
        actor_loss = -risk_q_value(pi_taus, pi_quantiles, args.risk, risk_param).mean()  # Q_beta
        actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        actor_opt.step()
        return actor_loss.detach()

    @torch.no_grad()
    def update_target():
        """Polyak averaging theta' <- theta' + tau (theta - theta') of critics and actor, one fused op."""
        torch._foreach_lerp_(target_params, online_params, args.tau)

    actor_loss = None  # until the first delayed actor update
    fractions = None  # the last batch's proposed fractions, for the histogram at each evaluation

    # --compile: each compiled; on CUDA each then captured whole as one CUDA graph (utils.compile)
    update_critic, update_actor, update_target = (compile_update(fn, args.compile, device)
                                                  for fn in (update_critic, update_actor, update_target))

    def update(step):
        nonlocal actor_loss, fractions
        batch = rb.sample(args.batch_size)
        critic_loss, frac_loss, inner_taus, (q_mean, entropy, spread) = update_critic(*batch)
        fractions = inner_taus.clone()  # kept for the histogram: a CUDA graph's output lives until its next replay
        if step % args.policy_delay == 0:
            actor_loss = update_actor(batch[0]).clone()  # kept for logging, likewise
            update_target()
            nonfinite.record(step, critic_loss, frac_loss, actor_loss)
        else:
            nonfinite.record(step, critic_loss, frac_loss)
        if step % args.log_freq == 0:
            nonfinite.check()
            writer.add_scalar("losses/critic_loss", critic_loss.item(), step)
            if actor_loss is not None:  # the last actor update's
                writer.add_scalar("losses/actor_loss", actor_loss.item(), step)
            writer.add_scalar("values/q_mean", q_mean.item(), step)
            writer.add_scalar("losses/fraction_loss", frac_loss.item(), step)
            writer.add_scalar("values/fraction_entropy", entropy.item(), step)
            writer.add_scalar("values/fraction_tv_from_uniform", spread.item(), step)

    # a0 from the evaluated (online) actor, then the target actor, as the Bellman target follows it
    calibrate = Calibration(run, actor, partial(critic_distribution, critic, fpn),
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
                if fractions is not None and fractions.numel():
                    writer.add_histogram("values/fractions", fractions.cpu(), step)
            run.end_step(step)  # steps/s, checkpoint.pt every --checkpoint-freq, the progress bar
    return run.finish()


if __name__ == "__main__":
    main(train, Args)
