"""SAC with an expected-value critic (twin MSE critics, clipped double-Q): the paper's baseline, single file.

Method: Haarnoja et al. 2018 (SAC, with automatic entropy tuning), the non-distributional agent the
paper (Grün et al. 2022) compares its six with. Each twin critic predicts Q(s, a); the target takes
the lower of the two target critics. `diff algos/sac.py algos/sac_qr.py` shows what a distributional
critic changes, and nothing else.

    python algos/sac.py --env HopperBulletEnv-v0

Choices the paper leaves open, and ours (one line of why each):
- Everything but the critic as sac_qr's (tanh, widths 256, updates every step, polyak 0.005, log std
  in [-20, 2], learning_starts 5000): the comparison then isolates the critic.
- Critic loss: 0.5 * the sum over the critics of each one's MSE to the target, SB3's.
- Target: min over both target critics of Q(s', a') - alpha log pi(a'|s'), SB3's clipped double-Q.
- Learning rate 3e-4, SB3's default for SAC (the paper's table gives none for its baselines, which
  were SB3's implementations): for critic, actor and entropy coefficient, as SB3 does.
- A time-limit end (truncated) bootstraps from the real final observation; only terminated stops it.
- No --risk and no quantile flags: an expected-value critic has no distribution to distort
  (each is refused with one error line). Calibration: the critic's Q as a one-atom distribution.
Evaluation, calibration, stochastic tasks, video, W&B, resume: docs/features.md (utils/).
"""

import math
from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from utils import checks
from utils.buffer import ReplayBuffer
from utils.calibration import Calibration
from utils.compile import compile_update
from utils.envs import to_env_action
from utils.ensemble import EnsembleLinear, frozen_view
from utils.run import Run, RunArgs, main


@dataclass
class Args(RunArgs):
    # the distributional scripts' flags that this one refuses, and why (utils.run.main)
    REFUSED: ClassVar[dict] = {flag: "an expected-value critic has no quantiles" for flag in (
        "--n-quantiles", "--kappa", "--n-target-quantiles", "--n-policy-quantiles", "--fraction-sampling",
        "--tau-sampling", "--tau-sampling-target", "--target-atom-weights")}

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
    learning_rate: float = 3e-4
    """Adam learning rate of critic, actor and entropy coefficient (SB3's SAC default)"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of actor and critic"""
    n_critics: int = 2
    """number of critics (the paper uses 2)"""
    alpha: float = 0.2
    """entropy coefficient (its start value when autotuned)"""
    autotune: bool = True
    """tune alpha automatically towards the target entropy -dim(A)"""


def check_args(args: Args):
    """The method's flags (utils.run checks the rest)."""
    checks.at_least_one(args, "buffer_size", "batch_size", "hidden_dim", "n_critics")
    checks.not_negative(args, "learning_starts", "alpha")
    checks.positive(args, "learning_rate")
    checks.check_discount(args)
    if args.risk != "neutral":
        raise checks.UserError("--risk needs a distributional critic (the return's distribution to distort): "
                               "use sac_qr, sac_iqn or sac_fqf")


# ---------------------------------------------------------------------------------------------
# The math of the method
# ---------------------------------------------------------------------------------------------


def mse_loss(q_values: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The critics' loss, SB3's: half the sum over the critics of each one's mean squared error.

        L = 1/2 sum_k mean_b (Q_k(s_b, a_b) - y_b)^2

    q_values (C, B), target (B,) (never differentiated) -> a scalar.
    """
    return 0.5 * (q_values - target.detach()).pow(2).mean(-1).sum()


def bellman_target(rewards, terminated, next_q, next_log_prob, alpha, gamma: float):
    """Soft Bellman target with clipped double-Q:

        y = r + gamma * (1 - terminated) * (min_k Q'_k(s', a') - alpha * log pi(a'|s'))

    rewards (B,), terminated (B,) in {0, 1}, next_q (C, B), next_log_prob (B,), alpha scalar -> (B,).
    Only `terminated` stops bootstrapping: a time-limit end bootstraps.
    """
    soft_q = next_q.min(dim=0).values - alpha * next_log_prob
    return rewards + gamma * (1 - terminated) * soft_q


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------


class Critics(nn.Module):
    """n_critics critics, each (s, a) -> Q(s, a): (C, B)."""

    def __init__(self, obs_dim, act_dim, hidden_dim, n_critics, activation=nn.Tanh):
        super().__init__()
        self.n_critics = n_critics
        self.net = nn.Sequential(
            EnsembleLinear(n_critics, obs_dim + act_dim, hidden_dim),
            activation(),
            EnsembleLinear(n_critics, hidden_dim, hidden_dim),
            activation(),
            EnsembleLinear(n_critics, hidden_dim, 1),
        )

    def forward(self, obs, action):
        x = torch.cat([obs, action], dim=-1)
        return self.net(x.expand(self.n_critics, *x.shape)).squeeze(-1)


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
    """The critic's Z(s, a) for one (s, a): one atom, the lower critic's Q, of probability 1 (the
    point estimate the target uses) -> (atoms (1,), weights (1,), Q), numpy."""
    q = critic(obs.unsqueeze(0), action.unsqueeze(0))[:, 0].min()
    return np.array([float(q)]), np.ones(1), float(q)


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
    critic = Critics(obs_dim, act_dim, args.hidden_dim, args.n_critics).to(device)
    critic_target = Critics(obs_dim, act_dim, args.hidden_dim, args.n_critics).to(device)
    critic_target.load_state_dict(critic.state_dict())
    critic_target.requires_grad_(False)
    capturable = args.compile and device.type == "cuda"  # optimiser state on the GPU, for the CUDA graphs
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, capturable=capturable)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, capturable=capturable)
    target_entropy = -float(act_dim)
    log_alpha = torch.tensor(math.log(args.alpha) if args.alpha > 0 else -30.0, device=device, requires_grad=True)
    alpha_opt = torch.optim.Adam([log_alpha], lr=args.learning_rate, capturable=capturable)
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)

    start_step = run.resume(dict(actor=actor, critic=critic, critic_target=critic_target, actor_opt=actor_opt,
                                 critic_opt=critic_opt, rb=rb, alpha_opt=alpha_opt), log_alpha=log_alpha)
    run.model = dict(hidden_dim=args.hidden_dim, n_critics=args.n_critics,  # model.pt: what algos/evaluate.py rebuilds from
                     actor=actor, critic=critic, log_alpha=log_alpha)
    writer, nonfinite = run.writer, run.nonfinite

    # The update: three plain functions of the method, compiled whole under --compile (on a GPU each
    # one CUDA graph). The batch is sampled outside them; they return device tensors, read only to log.
    critic_params, target_params = list(critic.parameters()), list(critic_target.parameters())
    frozen_critic = frozen_view(critic)

    def update_critic(obs, actions, rewards, next_obs, terminated):
        """One Adam step of the critics on the MSE to the soft target -> (loss, mean predicted Q)."""
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            next_actions, next_log_prob = actor(next_obs)
            next_q = critic_target(next_obs, next_actions)  # (C, B)
            target = bellman_target(rewards, terminated, next_q, next_log_prob, alpha, args.gamma)
        q_values = critic(obs, actions)  # (C, B)
        critic_loss = mse_loss(q_values, target)
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_opt.step()
        return critic_loss.detach(), q_values.detach().mean()

    def update_actor(obs):
        """One Adam step of the actor on alpha log pi - min_k Q_k, one of alpha -> (actor loss, alpha loss)."""
        alpha = log_alpha.exp().detach()
        pi_actions, log_prob = actor(obs)
        # the critic is a constant of the actor's loss: its frozen view, no weight gradients
        q_pi = frozen_critic(obs, pi_actions).min(dim=0).values  # (B,)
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
