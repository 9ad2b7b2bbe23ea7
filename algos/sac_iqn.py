"""SAC with an implicit quantile critic at sampled fractions (IQN style), single file.

Method: Grün et al. 2022, "Invariance to Quantile Selection in Distributional Continuous Control";
critic: Dabney et al. 2018 (IQN); base algorithm: Haarnoja et al. 2018 (SAC, with automatic
entropy tuning). Each twin critic takes a fraction tau as an input and predicts the quantile value
Z(s, a, tau) = F^{-1}_{Z(s, a)}(tau); it is trained at N fractions tau ~ U(0, 1) sampled afresh for
every forward pass; Q(s, a) is the mean over sampled fractions.

    python algos/sac_iqn.py --env HopperBulletEnv-v0 --n-quantiles 7

Choices the paper leaves open, and ours (one line of why each):
- Twin-critic target: per sample, the critic with the lower mean supplies all target atoms: the
  distributional clipped double-Q, so the target stays one coherent distribution.
- Actor: maximise min over both critics of Q - alpha log pi, as SAC. Loss: the sum of both critics'.
- Target atoms: the target critic at N' fresh fractions tau' ~ U(0, 1), as IQN; actor's Q: the mean
  over K fresh fractions; N' = K = N by default (0 = "as N"): one flag sets the method's resolution.
- Fractions per row, as IQN (--fraction-sampling pool): each pass draws a stratified pool of P = 128
  fractions (k + U_k) / P, embeds it once, and each row keeps N of them drawn with replacement: each
  fraction is U(0, 1), the shared pool is nearly uniform. Critic-gradient variance from the fractions
  (one fixed batch): 1.0x, 1.4x, 1.5x exact per-row IQN's at N = 7, 51, 100, against 74-79x for one
  set shared by the batch; one (C, B, E) x (C, E, P) matmul per pass (docs/results/fraction-sampling.md).
  `per-row` (IQN exactly, 5.8x sac_qr's time at N = 51) and `shared` stay for comparison.
- `--fraction-sampling fixed`: QR's (2i + 1) / (2N) in the prediction, the target and the actor: the
  implicit network without sampled fractions, to tell its share of the gap to sac_qr from theirs;
  `--target-policy-fractions fixed` fixes only the target's and the actor's (the loss's stay sampled).
- Both critics see the same fractions in each row: their atoms are compared like for like.
- Sampled fractions are clamped into [eps, 1 - eps] (eps = 2^-23): torch.rand can return exactly 0.
- Merge: psi(s, a) (the second hidden layer, width E) times phi(tau), right before the linear output
  (E -> 1; IQN merges one layer earlier): no hidden layer runs B x N times. `--merge-hidden-dim H`:
  IQN's order, a ReLU layer of H units between merge and output (B x N x E x H more a pass).
- E = 256 = the hidden width: the paper's 3136 is the Atari conv-feature size (7 x 7 x 64).
- Fraction embedding phi_c(tau) = ReLU(W_c cos(pi i tau) + b_c), i = 0..63, one per critic, as IQN.
- Hidden width 256 (the paper's 265: a typo); one learning rate (paper: 6e-4) for critic, actor and
  entropy coefficient; updates every step, polyak 0.005, log std in [-20, 2]: SB3's SAC.
- learning_starts 5000 uniform random steps (CleanRL's; SB3's 100 overfits a few transitions);
  default N = 25, between the paper's 7 and 51 (its main result: N barely matters).
- A time-limit end (truncated) bootstraps from the real final observation; only terminated stops it.
- --risk: the actor's Q_beta is the mean of the critic at beta(tau) of its K fractions (as IQN);
  the loss's and the target's fractions stay U(0, 1). --tau-sampling forces the training fractions
  only (utils/forced_fractions.py); calibration reads the critic at (2i + 1) / 200, i < 100 (under
  --fraction-sampling fixed at its N fractions).
Evaluation, calibration, stochastic tasks, risk, video, W&B, resume: docs/features.md (utils/).
"""

import math
from dataclasses import dataclass
from functools import partial
from typing import Literal, Optional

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
from utils.forced_fractions import fraction_sampler, parse_tau_sampling
from utils.risk import distortion
from utils.run import Run, RunArgs, main


@dataclass
class Args(RunArgs):
    n_quantiles: int = 25
    """number N of sampled fractions each critic predicts quantiles at, per update"""
    n_target_quantiles: int = 0
    """number N' of fresh fractions the target critic is evaluated at (0: same as --n-quantiles)"""
    n_policy_quantiles: int = 0
    """number K of fresh fractions the actor's Q is the mean over (0: same as --n-quantiles)"""
    fraction_sampling: Literal["pool", "per-row", "shared", "fixed"] = "pool"
    """how rows get their fractions: pool (each row its own N of a fresh stratified pool), per-row
    (each row N of its own, IQN exactly, costly), shared (one set for the whole batch), fixed (QR's
    (2i + 1) / (2N) in the prediction, the target and the actor: the implicit network without sampling)"""
    target_policy_fractions: Literal["as-training", "fixed"] = "as-training"
    """the target's N' and the actor's K fractions: as the loss's (--fraction-sampling), or fixed, QR's
    (2i + 1) / (2N') and (2i + 1) / (2K), while the loss's stay sampled"""
    fraction_pool: int = 128
    """size P of the stratified pool of --fraction-sampling pool"""
    tau_sampling: str = "uniform"
    """distribution of the critic's training fractions: uniform, beta:A,B (Beta(A, B)) or clustered:K
    (K fixed random points plus a small jitter): forced fractions, the paper's open question"""
    tau_sampling_target: str = "uniform"
    """distribution of the target's fractions, as --tau-sampling (uniform keeps the whole target distribution)"""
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
    learning_rate: float = 6e-4
    """Adam learning rate of critic, actor and entropy coefficient (the paper's SAC-IQN value)"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of actor and critic"""
    embedding_dim: int = 256
    """width E of the critic's state-action features (its second hidden layer) and fraction embedding"""
    n_cosines: int = 64
    """number of cosines cos(pi i tau), i = 0..n-1, the fraction embedding starts from"""
    merge_hidden_dim: int = 0
    """0: the linear output right after the Hadamard merge; H > 0: a ReLU layer of H units between merge and output, as IQN's own network"""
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
    checks.at_least_one(args, "n_quantiles", "buffer_size", "batch_size", "hidden_dim", "n_critics", "embedding_dim",
                        "n_cosines", "fraction_pool")
    checks.not_negative(args, "learning_starts", "alpha", "n_target_quantiles", "n_policy_quantiles", "merge_hidden_dim")
    checks.positive(args, "learning_rate", "kappa")
    checks.check_discount(args)
    parse_tau_sampling(args.tau_sampling)
    parse_tau_sampling(args.tau_sampling_target, "--tau-sampling-target")
    if args.fraction_sampling == "fixed" and (args.tau_sampling, args.tau_sampling_target) != ("uniform", "uniform"):
        raise checks.UserError("--fraction-sampling fixed takes no --tau-sampling or --tau-sampling-target: "
                               "its fractions are (2i + 1) / (2N)")
    if args.target_policy_fractions == "fixed" and args.tau_sampling_target != "uniform":
        raise checks.UserError("--target-policy-fractions fixed takes no --tau-sampling-target: "
                               "the target's fractions are (2i + 1) / (2N')")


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


def fixed_fractions(n_quantiles: int, device=None) -> torch.Tensor:
    """The QR-DQN fractions tau_hat_i = (2i + 1) / (2N), i = 0..N-1: shape (N,) (--fraction-sampling fixed)."""
    i = torch.arange(n_quantiles, device=device, dtype=torch.float32)
    return (2 * i + 1) / (2 * n_quantiles)


def draw_fractions(scheme: str, rows: int, n: int, pool_size: int, device=None, sampler=None):
    """The fractions of one critic pass over a batch of `rows`, as (taus, index) for the critic:

        pool     taus = stratified_pool(P) (P,), index (rows, n) iid uniform over 0..P-1:
                 row b is at taus[index[b]], n fractions of its own, each U(0, 1)
        per-row  taus (rows, n) iid U(0, 1), index None: IQN exactly (rows x n embeddings)
        shared   taus (n,) iid U(0, 1), index None: one set for every row
        fixed    taus (n,) = (2i + 1) / (2n), index None: QR's fractions, the same in every pass

    With a sampler (--tau-sampling other than uniform) its draws replace the U(0, 1) ones: the pool
    is then P iid draws. Every critic of the pass uses the same fractions (compared like for like).
    """
    if scheme == "fixed":
        return fixed_fractions(n, device), None
    if scheme == "pool":
        taus = stratified_pool(pool_size, device) if sampler is None else sampler((pool_size,))
        return taus, torch.randint(pool_size, (rows, n), device=device)
    shape = (n,) if scheme == "shared" else (rows, n)
    if sampler is not None:
        return sampler(shape), None
    if scheme == "per-row":
        return sample_fractions(n, device, rows), None
    return sample_fractions(n, device), None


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


def bellman_target(rewards, terminated, next_atoms, next_log_prob, alpha, gamma: float):
    """Soft distributional Bellman target, one per target atom:

        T_j = r + gamma * (1 - terminated) * (Z'_j - alpha * log pi(a'|s'))

    rewards (B,), terminated (B,) in {0, 1}, next_atoms (B, M), next_log_prob (B,), alpha scalar
    -> (B, M). Only `terminated` stops bootstrapping: a time-limit end bootstraps.
    """
    soft_atoms = next_atoms - alpha * next_log_prob.unsqueeze(-1)
    return rewards.unsqueeze(-1) + gamma * (1 - terminated.unsqueeze(-1)) * soft_atoms


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------


class ImplicitQuantileCritics(nn.Module):
    """n_critics critics, each (s, a, tau) -> the quantile value Z(s, a, tau): (C, B, N) for N taus.

        psi_c(s, a) = act(L2_c(act(L1_c([s, a]))))                 state-action features, width E
        phi_c(tau)  = ReLU(W_c cos(pi i tau) + b_c), i = 0..63     fraction embedding (64 cosines), width E
        Z_c(s, a, tau) = w_c . (psi_c(s, a) * phi_c(tau)) + b_c     Hadamard merge, linear output
        Z_c(s, a, tau) = w_c . ReLU(V_c (psi_c(s, a) * phi_c(tau)) + v_c) + b_c    with merge_hidden_dim H > 0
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
        self.fraction_embedding = nn.Sequential(EnsembleLinear(n_critics, n_cosines, embedding_dim), nn.ReLU())
        self.after_merge = (nn.Sequential(EnsembleLinear(n_critics, embedding_dim, merge_hidden_dim), nn.ReLU())
                            if merge_hidden_dim else None)
        self.out = EnsembleLinear(n_critics, merge_hidden_dim or embedding_dim, 1)

    def merge(self, features, embedding):
        """Hadamard merge and output layer, for fractions shared by the rows, in one batched matmul:

            Z_c[b, n] = sum_e w_c[e] * psi_c[b, e] * phi_c[n, e] + b_c  =  ((psi_c * w_c) @ phi_c^T)[b, n] + b_c

        features psi (C, B, E), embedding phi (C, N, E) -> (C, B, N). The (C, B, N, E) product is
        never formed: the cost is that of one (C, B, E) x (C, E, N) matmul (but for merge_hidden_dim).
        """
        if self.after_merge is not None:
            return self.through_hidden(features.unsqueeze(2) * embedding.unsqueeze(1))
        scaled = features * self.out.weight.transpose(1, 2)  # (C, B, E) * (C, 1, E)
        return torch.baddbmm(self.out.bias, scaled, embedding.transpose(1, 2))

    def merge_per_row(self, features, embedding):
        """Hadamard merge and output layer, for fractions of each row's own:

            Z_c[b, n] = sum_e w_c[e] * psi_c[b, e] * phi_c[b, n, e] + b_c

        features psi (C, B, E), embedding phi (C, B, N, E) -> (C, B, N).
        """
        if self.after_merge is not None:
            return self.through_hidden(features.unsqueeze(2) * embedding)
        scaled = features * self.out.weight.transpose(1, 2)  # (C, B, E) * (C, 1, E)
        return (embedding * scaled.unsqueeze(2)).sum(-1) + self.out.bias

    def through_hidden(self, merged):
        """The merge's layer and the output, merge_hidden_dim > 0:

            Z_c[b, n] = w_c . ReLU(V_c m_c[b, n] + v_c) + b_c,   m_c[b, n] = psi_c[b] * phi_c[(b,) n]

        merged m (C, B, N, E) -> (C, B, N): B x N x E x H multiply-adds per critic."""
        members, rows, n, width = merged.shape
        return self.out(self.after_merge(merged.reshape(members, rows * n, width))).view(members, rows, n)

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
        if index is not None and self.after_merge is not None:  # the hidden layer at each row's N, not all P
            return self.merge_per_row(features, embedding[:, index])
        quantiles = self.merge(features, embedding)  # (C, B, N), or (C, B, P) at a pool
        return quantiles if index is None else quantiles.gather(-1, index.expand(members, *index.shape))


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


CALIBRATION_FRACTIONS = 100  # the critic's Z(s0, a0) at the fixed grid (2i + 1) / 200 (N under --fraction-sampling fixed)


@torch.no_grad()
def critic_distribution(critic, obs, action, n_fractions: int = CALIBRATION_FRACTIONS):
    """The critic's Z(s, a) for one (s, a): its quantiles at the fractions (2i + 1) / (2n) (of the
    critic with the lower Q), each of probability 1/n -> (atoms (n,), weights (n,), Q), numpy.
    n = 100; under --fraction-sampling fixed n = N: the critic is trained at those fractions alone,
    and read between them it is not the distribution it learned."""
    taus = fixed_fractions(n_fractions, obs.device)
    quantiles = critic(obs.unsqueeze(0), action.unsqueeze(0), taus)[:, 0]  # (C, 100)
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
    critic = ImplicitQuantileCritics(obs_dim, act_dim, args.hidden_dim, args.embedding_dim, args.n_cosines,
                                     args.n_critics, merge_hidden_dim=args.merge_hidden_dim).to(device)
    critic_target = ImplicitQuantileCritics(obs_dim, act_dim, args.hidden_dim, args.embedding_dim, args.n_cosines,
                                            args.n_critics, merge_hidden_dim=args.merge_hidden_dim).to(device)
    critic_target.load_state_dict(critic.state_dict())
    critic_target.requires_grad_(False)
    capturable = args.compile and device.type == "cuda"  # optimiser state on the GPU, for the CUDA graphs
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, capturable=capturable)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, capturable=capturable)
    target_entropy = -float(act_dim)
    log_alpha = torch.tensor(math.log(args.alpha) if args.alpha > 0 else -30.0, device=device, requires_grad=True)
    alpha_opt = torch.optim.Adam([log_alpha], lr=args.learning_rate, capturable=capturable)
    n_target_quantiles = args.n_target_quantiles or args.n_quantiles  # N'
    n_policy_quantiles = args.n_policy_quantiles or args.n_quantiles  # K

    # --tau-sampling's distributions of the training and the target fractions (None: uniform)
    train_sampler = fraction_sampler(args.tau_sampling, args.seed, device)
    # the same seed: clustered:K for both reads the target at the K points the critic is trained at
    target_sampler = fraction_sampler(args.tau_sampling_target, args.seed, device)

    def fractions(n, sampler=None, scheme=args.fraction_sampling):  # (taus, index) of one critic pass over a batch
        return draw_fractions(scheme, args.batch_size, n, args.fraction_pool, device, sampler)

    # the target's and the actor's scheme: the loss's, or fixed (--target-policy-fractions)
    outside_loss = "fixed" if args.target_policy_fractions == "fixed" else args.fraction_sampling

    def policy_fractions(n):  # the actor's: beta(tau) of a fresh draw (--risk; neutral: tau itself)
        taus, index = fractions(n, scheme=outside_loss)
        return distortion(taus, args.risk, run.risk_param), index
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)

    start_step = run.resume(dict(actor=actor, critic=critic, critic_target=critic_target, actor_opt=actor_opt,
                                 critic_opt=critic_opt, rb=rb, alpha_opt=alpha_opt), log_alpha=log_alpha)
    run.model = dict(hidden_dim=args.hidden_dim, n_quantiles=args.n_quantiles, n_critics=args.n_critics,  # model.pt: what algos/evaluate.py rebuilds from
                     embedding_dim=args.embedding_dim, n_cosines=args.n_cosines,
                     merge_hidden_dim=args.merge_hidden_dim, actor=actor, critic=critic, log_alpha=log_alpha, fraction_sampling=args.fraction_sampling)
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
            # N' fresh fractions per row, independent of the prediction's; the same for both critics
            next_quantiles = critic_target(next_obs, next_actions, *fractions(n_target_quantiles, target_sampler, outside_loss))  # (C, B, N')
            next_atoms = lower_critic_atoms(next_quantiles, next_quantiles.mean(-1))
            target = bellman_target(rewards, terminated, next_atoms, next_log_prob, alpha, args.gamma)
        taus, index = fractions(args.n_quantiles, train_sampler)
        quantiles = critic(obs, actions, taus, index)  # (C, B, N)
        # the sum over critics of each critic's loss: the function averages over its leading dims
        critic_loss = quantile_huber_loss(quantiles, target, row_fractions(taus, index), args.kappa, huber_terms) * args.n_critics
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
        q_pi = frozen_critic(obs, pi_actions, *policy_fractions(n_policy_quantiles)).mean(-1).min(dim=0).values  # (B,): Q_beta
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

    calibration_fractions = args.n_quantiles if args.fraction_sampling == "fixed" else CALIBRATION_FRACTIONS
    calibrate = Calibration(run, actor, partial(critic_distribution, critic, n_fractions=calibration_fractions),
                            partial(target_policy, actor, log_alpha))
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
