"""TD3 with an expected-value critic (twin MSE critics, clipped double-Q): the paper's baseline, single file.

Method: Fujimoto et al. 2018 (TD3), the non-distributional agent the paper (Grün et al. 2022)
compares its six with. Each twin critic predicts Q(s, a); the target takes the lower of the two
target critics at the smoothed target action. `diff algos/td3.py algos/td3_qr.py` shows what a
distributional critic changes, and nothing else.

    python algos/td3.py --env HopperBulletEnv-v0

Choices the paper leaves open, and ours (one line of why each):
- Everything but the critic as td3_qr's (ReLU, as SB3's TD3; widths 256; critic every step, actor and
  targets every 2nd, polyak 0.005; target noise 0.2 clipped at 0.5; exploration noise 0.1;
  learning_starts 5000): the comparison then isolates the critic.
- Critic loss: the sum over the critics of each one's MSE to the target, SB3's TD3.
- Target: min over both target critics of Q(s', a' + clipped noise), TD3's clipped double-Q.
- Actor: maximise the first critic's Q, as TD3.
- Learning rate 1e-3, SB3's default for TD3 (the paper's table gives none for its baselines, which
  were SB3's implementations): for critic and actor, as SB3 does.
- A time-limit end (truncated) bootstraps from the real final observation; only terminated stops it.
- No --risk and no quantile flags: an expected-value critic has no distribution to distort
  (each is refused with one error line). Calibration: the critic's Q as a one-atom distribution.
Evaluation, calibration, stochastic tasks, video, W&B, resume: docs/features.md (utils/).
"""

from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import numpy as np
import torch
import torch.nn as nn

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
    learning_rate: float = 1e-3
    """Adam learning rate of critic and actor (SB3's TD3 default)"""
    hidden_dim: int = 256
    """units in each of the two hidden layers of actor and critic"""
    n_critics: int = 2
    """number of critics (the paper uses 2)"""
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
    checks.at_least_one(args, "buffer_size", "batch_size", "hidden_dim", "n_critics", "policy_delay")
    checks.not_negative(args, "learning_starts", "exploration_noise", "policy_noise", "noise_clip")
    checks.positive(args, "learning_rate")
    checks.check_discount(args)
    if args.risk != "neutral":
        raise checks.UserError("--risk needs a distributional critic (the return's distribution to distort): "
                               "use td3_qr, td3_iqn or td3_fqf")


# ---------------------------------------------------------------------------------------------
# The math of the method
# ---------------------------------------------------------------------------------------------


def mse_loss(q_values: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The critics' loss, SB3's TD3: the sum over the critics of each one's mean squared error.

        L = sum_k mean_b (Q_k(s_b, a_b) - y_b)^2

    q_values (C, B), target (B,) (never differentiated) -> a scalar.
    """
    return (q_values - target.detach()).pow(2).mean(-1).sum()


def bellman_target(rewards, terminated, next_q, gamma: float):
    """Bellman target with clipped double-Q:

        y = r + gamma * (1 - terminated) * min_k Q'_k(s', a')

    rewards (B,), terminated (B,) in {0, 1}, next_q (C, B) -> (B,).
    Only `terminated` stops bootstrapping: a time-limit end bootstraps.
    """
    return rewards + gamma * (1 - terminated) * next_q.min(dim=0).values


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------


class Critics(nn.Module):
    """n_critics critics, each (s, a) -> Q(s, a): (C, B)."""

    def __init__(self, obs_dim, act_dim, hidden_dim, n_critics, activation=nn.ReLU):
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
        members = self.net[0].weight.shape[0]  # C, or fewer in a frozen_view(members=...)
        return self.net(x.expand(members, *x.shape)).squeeze(-1)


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
    """The critic's Z(s, a) for one (s, a): one atom, the lower critic's Q, of probability 1 (the
    point estimate the target uses) -> (atoms (1,), weights (1,), Q), numpy."""
    q = critic(obs.unsqueeze(0), action.unsqueeze(0))[:, 0].min()
    return np.array([float(q)]), np.ones(1), float(q)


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
    critic = Critics(obs_dim, act_dim, args.hidden_dim, args.n_critics).to(device)
    critic_target = Critics(obs_dim, act_dim, args.hidden_dim, args.n_critics).to(device)
    critic_target.load_state_dict(critic.state_dict())
    critic_target.requires_grad_(False)
    capturable = args.compile and device.type == "cuda"  # optimiser state on the GPU, for the CUDA graphs
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, capturable=capturable)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.learning_rate, capturable=capturable)
    rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)

    start_step = run.resume(dict(actor=actor, critic=critic, critic_target=critic_target, actor_opt=actor_opt,
                                 critic_opt=critic_opt, rb=rb, actor_target=actor_target))
    run.model = dict(hidden_dim=args.hidden_dim, n_critics=args.n_critics,  # model.pt: what algos/evaluate.py rebuilds from
                     actor=actor, critic=critic,
                     actor_target=actor_target, policy_noise=args.policy_noise, noise_clip=args.noise_clip)
    writer, nonfinite = run.writer, run.nonfinite

    # The update: three plain functions of the method, compiled whole under --compile (on a GPU each
    # one CUDA graph). The batch is sampled outside them; they return device tensors, read only to log.
    online_params = list(critic.parameters()) + list(actor.parameters())
    target_params = list(critic_target.parameters()) + list(actor_target.parameters())
    first_critic = frozen_view(critic, members=1)

    def update_critic(obs, actions, rewards, next_obs, terminated):
        """One Adam step of the critics on the MSE to the target -> (loss, mean predicted Q)."""
        with torch.no_grad():
            noise = (torch.randn_like(actions) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
            next_actions = (actor_target(next_obs) + noise).clamp(-1.0, 1.0)
            next_q = critic_target(next_obs, next_actions)  # (C, B)
            target = bellman_target(rewards, terminated, next_q, args.gamma)
        q_values = critic(obs, actions)  # (C, B)
        critic_loss = mse_loss(q_values, target)
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_opt.step()
        return critic_loss.detach(), q_values.detach().mean()

    def update_actor(obs):
        """One Adam step of the actor on -Q_1(s, pi(s)), the first critic's -> the actor loss."""
        # the first critic only, as a constant of the actor's loss: its frozen view, no weight gradients
        actor_loss = -first_critic(obs, actor(obs)).mean()  # (1, B) -> scalar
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
