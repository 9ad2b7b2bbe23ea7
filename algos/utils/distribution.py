"""The critic's return distribution along an episode, as pictures: evaluate.py's --distribution (a
panel beside each MP4 frame) and --distribution-plot (the episode as a fan chart), and
bench/experiments/quantile_functions.py (several runs' quantile functions at the same states).

Built on the two hooks calibration uses (utils/calibration.py), rebuilt from model.pt with the
script's own classes (no network code here): critic_distribution(obs, action) -> (atoms, weights, Q)
and target_policy(obs) -> (action, the term its target subtracts). The critic predicts the return of
the policy its Bellman target describes, not the deterministic evaluation actor's: SAC's stochastic
actor with -alpha log pi at every later step, TD3's target actor with its clipped smoothing noise. So
the episodes drawn here are acted by target_policy, and the realised return set beside Z(s_t, a_t) is
the one the critic describes:

    G_t = r_t + gamma * (G_{t+1} - e_{t+1}),   e = alpha log pi(a|s) (SAC), 0 (TD3)

Where the episode ends at a time limit the target bootstraps, so the rollout goes on past it (no
frames) until gamma^k < 1e-3, as calibration's; a termination ends it (G after it is 0).
The distribution is the hook's: atoms x_i of probability w_i (QR: its N quantiles, 1/N each; IQN:
the quantile function at the fixed grid calibration reads; FQF: its N quantiles at the learned
fractions, of the steps' widths; td3.py and sac.py: one atom, Q). Its quantile at level u is the
left-continuous staircase of the sorted atoms, F^-1(u) = min{x_(i): w_(1) + ... + w_(i) >= u}.
"""

from dataclasses import dataclass
from functools import partial

import numpy as np
import torch

from utils.calibration import calibration_horizon
from utils.envs import to_env_action
from utils.video import Mp4Writer, even

BANDS = (0.5, 0.9)  # the central bands of the fan chart, and the coverage it reports
LEVEL_TOLERANCE = 1e-6  # float32 cumulative weights: 0.25 may sum to 0.2499999
PANEL_WIDTH = 1.3  # the panel's width, in frame heights


class MissingModelField(Exception):
    """model.pt lacks what the pictures need (a model.pt made before they were saved)."""


def needed_fields(algo: str, model: dict, policy: bool = True) -> list:
    """The model.pt fields the hooks need for this script: the critic, FQF's fraction proposals, and for
    the target policy and the return it gets gamma, SAC's log alpha, TD3's target actor and noise."""
    fields = ["critic", "n_critics"] + (["fpn"] if "fqf" in algo else [])
    if policy:
        fields += ["gamma"] + (["log_alpha"] if algo.startswith("sac") else ["actor_target", "policy_noise", "noise_clip"])
    return [f for f in fields if f not in model]


def distribution_hooks(script, algo: str, model: dict, device, policy: bool = True):
    """(critic_distribution(obs, action), target_policy(obs), or None without `policy`) of a model.pt, its
    networks rebuilt by the script's own classes, on `device`. Raises MissingModelField for an older model.pt."""
    missing = needed_fields(algo, model, policy)
    if missing:
        raise MissingModelField(", ".join(missing))
    dims = (model["obs_dim"], model["act_dim"], model["hidden_dim"])
    if "fpn" in model:  # FQF: the implicit critic at the fractions its FPN proposes
        critic = script.ImplicitQuantileCritics(*dims, model["embedding_dim"], model["n_cosines"], model["n_critics"],
                                                merge_hidden_dim=model["merge_hidden_dim"])
        fpn = script.FractionProposals(model["embedding_dim"], model["n_quantiles"], model["n_critics"])
        fpn.load_state_dict(model["fpn"])
        fpn.to(device).eval()
        distribution = partial(script.critic_distribution, critic, fpn)
    elif "embedding_dim" in model:  # IQN: at calibration's grid (at its N fractions where it trained at them alone)
        critic = script.ImplicitQuantileCritics(*dims, model["embedding_dim"], model["n_cosines"], model["n_critics"],
                                                merge_hidden_dim=model["merge_hidden_dim"])
        fixed = model.get("fraction_sampling") == "fixed"
        distribution = partial(script.critic_distribution, critic,
                               n_fractions=model["n_quantiles"] if fixed else script.CALIBRATION_FRACTIONS)
    elif "n_quantiles" in model:  # QR
        critic = script.QuantileCritics(*dims, model["n_quantiles"], model["n_critics"])
        distribution = partial(script.critic_distribution, critic)
    else:  # td3.py, sac.py: the expected value
        critic = script.Critics(*dims, model["n_critics"])
        distribution = partial(script.critic_distribution, critic)
    critic.load_state_dict(model["critic"])
    critic.to(device).eval()
    if not policy:
        return distribution, None
    if algo.startswith("sac"):
        actor = script.Actor(*dims)
        actor.load_state_dict(model["actor"])
        log_alpha = torch.as_tensor(model["log_alpha"], dtype=torch.float32, device=device)
        policy = partial(script.target_policy, actor.to(device).eval(), log_alpha)
    else:
        actor_target = script.Actor(*dims)
        actor_target.load_state_dict(model["actor_target"])
        policy = partial(script.target_policy, actor_target.to(device).eval(), model["policy_noise"], model["noise_clip"])
    return distribution, policy


def return_to_go(rewards, entropy_terms, gamma: float) -> np.ndarray:
    """The return the critic describes from each step, G_t = r_t + gamma (G_{t+1} - e_{t+1}), G_T = 0.

    rewards (T,), entropy_terms (T,): e_t of the action taken at t (e_0 is not used: a_0 is given)
    -> (T,), float64.
    """
    rewards, entropy_terms = np.asarray(rewards, np.float64), np.asarray(entropy_terms, np.float64)
    g = np.zeros(len(rewards))
    after = 0.0  # G_{t+1} - e_{t+1}
    for t in range(len(rewards) - 1, -1, -1):
        g[t] = rewards[t] + gamma * after
        after = g[t] - entropy_terms[t]
    return g


def staircase_quantiles(atoms, weights, levels) -> np.ndarray:
    """F^-1(u) of the distribution sum_i w_i delta(x_i): the smallest sorted atom whose cumulative weight
    reaches u. atoms, weights (T, n) (or (n,)), levels (L,) in (0, 1) -> (T, L) (or (L,))."""
    atoms, weights = np.asarray(atoms, np.float64), np.asarray(weights, np.float64)
    order = np.argsort(atoms, axis=-1, kind="stable")
    sorted_atoms = np.take_along_axis(atoms, order, -1)
    cumulative = np.cumsum(np.take_along_axis(weights, order, -1), -1)
    cumulative /= cumulative[..., -1:]
    levels = np.asarray(levels, np.float64)
    # per row, the first index whose cumulative weight is >= u
    index = (cumulative[..., None, :] < levels[:, None] - LEVEL_TOLERANCE).sum(-1)
    index = np.minimum(index, atoms.shape[-1] - 1)
    return np.take_along_axis(sorted_atoms, index, -1)


def band_levels(band: float):
    """The symmetric levels of a central band: 0.5 -> (0.25, 0.75)."""
    return (1 - band) / 2, (1 + band) / 2


def coverage(atoms, weights, returns, bands=BANDS) -> dict:
    """{band: the share of steps whose realised return lies in [F^-1((1 - band) / 2), F^-1((1 + band) / 2)]}.

    atoms, weights (T, n), returns (T,).
    """
    returns = np.asarray(returns, np.float64)
    shares = {}
    for band in bands:
        low, high = staircase_quantiles(atoms, weights, band_levels(band)).T
        shares[band] = float(np.mean((returns >= low) & (returns <= high)))
    return shares


@dataclass
class Episode:
    """One episode acted by the target policy, with the critic's distribution at every step.

    observations (T, obs), actions (T, A): each (s_t, a_t); atoms, weights (T, n): Z(s_t, a_t); q, rewards,
    entropy_terms, returns (T,); frames: T + 1 rgb arrays (the reset's, then one per step) or None;
    env_return: the episode's undiscounted return; truncated: ended by a time limit.
    """
    observations: np.ndarray
    actions: np.ndarray
    atoms: np.ndarray
    weights: np.ndarray
    q: np.ndarray
    rewards: np.ndarray
    entropy_terms: np.ndarray
    returns: np.ndarray
    frames: list
    env_return: float
    truncated: bool

    @property
    def length(self) -> int:
        return len(self.q)


def act_episode(env, distribution, policy, gamma: float, device, render=False) -> Episode:
    """One episode from env.reset(), every action from the target policy, Z(s_t, a_t) at each step;
    past a time limit the rollout goes on (no frames, no distributions) to finish the returns-to-go."""
    obs, _ = env.reset()
    frames = [env.render()] if render else None
    observations, actions, atoms, weights, q, rewards, entropy_terms = [], [], [], [], [], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=device)
        with torch.no_grad():
            action, entropy_term = policy(obs_t)
            x, w, value = distribution(obs_t, action)
        observations.append(np.asarray(obs, np.float32))
        actions.append(action.cpu().numpy())
        atoms.append(np.asarray(x, np.float64))
        weights.append(np.asarray(w, np.float64))
        q.append(value)
        entropy_terms.append(float(entropy_term))
        obs, reward, terminated, truncated, _ = env.step(to_env_action(action.cpu().numpy(), env.action_space))
        rewards.append(float(reward))
        if render:
            frames.append(env.render())
    length, tail_rewards, tail_terms = len(rewards), [], []
    if truncated and not terminated:  # the target bootstraps here: the return goes on
        for _ in range(calibration_horizon(gamma)):
            with torch.no_grad():
                action, entropy_term = policy(torch.as_tensor(obs, dtype=torch.float32, device=device))
            tail_terms.append(float(entropy_term))
            obs, reward, terminated, _, _ = env.step(to_env_action(action.cpu().numpy(), env.action_space))
            tail_rewards.append(float(reward))
            if terminated:
                break
    returns = return_to_go(rewards + tail_rewards, entropy_terms + tail_terms, gamma)[:length]
    return Episode(np.stack(observations), np.stack(actions), np.stack(atoms), np.stack(weights), np.array(q), np.array(rewards), np.array(entropy_terms),
                   returns, frames, float(sum(rewards)), bool(truncated))


def staircase_xy(atoms, weights):
    """The staircase F^-1 of one distribution as step-plot coordinates (fractions, values)."""
    order = np.argsort(atoms, kind="stable")
    ends = np.cumsum(np.asarray(weights, np.float64)[order])
    values = np.asarray(atoms, np.float64)[order]
    return np.concatenate([[0.0], ends / ends[-1]]), np.concatenate([[values[0]], values])


class Panel:
    """The panel beside a video frame: Z(s_t, a_t) as its staircase quantile function, Q, and the
    realised return G_t; the y range fixed for the episode, so that the distribution's motion shows."""

    def __init__(self, episode: Episode, height: int, algo: str):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self.episode, dpi = episode, 100
        width = int(round(PANEL_WIDTH * height / 2)) * 2  # even: the video encoder's yuv420p
        self.fig, self.ax = plt.subplots(figsize=(width / dpi, height / dpi), dpi=dpi)
        values = np.concatenate([episode.atoms.ravel(), episode.returns, episode.q])
        low, high = float(values.min()), float(values.max())
        margin = 0.05 * (high - low or 1.0)
        self.ax.set_ylim(low - margin, high + margin)
        self.ax.set_xlim(0, 1)
        self.ax.set_xlabel("fraction tau", fontsize=7)
        self.ax.set_ylabel("quantile of the return", fontsize=7)
        self.ax.tick_params(labelsize=6)
        # no legend (it would hide the lines): the title names them
        (self.stairs,) = self.ax.step([0, 1], [0, 0], where="pre", color="C0", lw=1.5)
        self.q_line = self.ax.axhline(0, color="C0", ls=":", lw=1)
        self.return_line = self.ax.axhline(0, color="C3", ls="--", lw=1.2)
        self.title = self.ax.text(0.5, 1.01, "", transform=self.ax.transAxes, ha="center", va="bottom", fontsize=7)
        self.fig.text(0.5, 0.005, f"{algo}: acted by the policy its target describes", ha="center", fontsize=5)
        self.fig.tight_layout(pad=0.4, rect=(0, 0.03, 1, 0.9))
        # blitting: the axes, ticks and legend drawn once; each frame draws only what moves
        self.moving = (self.stairs, self.q_line, self.return_line, self.title)
        for artist in self.moving:
            artist.set_animated(True)
        self.fig.canvas.draw()
        self.background = self.fig.canvas.copy_from_bbox(self.fig.bbox)

    def draw(self, t: int) -> np.ndarray:
        """The panel at step t as an (height, width, 3) uint8 array."""
        e = self.episode
        self.stairs.set_data(*staircase_xy(e.atoms[t], e.weights[t]))
        self.q_line.set_ydata([e.q[t]] * 2)
        self.return_line.set_ydata([e.returns[t]] * 2)
        self.title.set_text(f"step {t}: critic's F^-1(tau), Q {e.q[t]:.1f} (dotted),\nreturn that followed {e.returns[t]:.1f} (dashed)")
        canvas = self.fig.canvas
        canvas.restore_region(self.background)
        for artist in self.moving:
            self.ax.draw_artist(artist)
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    def close(self):
        import matplotlib.pyplot as plt

        plt.close(self.fig)


def write_distribution_video(episode: Episode, path: str, fps: float, algo: str):
    """The MP4 (utils.video): frame t is the task beside the panel of step t (the reset's frame with step
    0's, the action of step 0 is taken from it; the frame after the last step with the last step's), one
    frame after the reset and one per step."""
    frames = [even(f) for f in episode.frames]
    panel, writer = Panel(episode, frames[0].shape[0], algo), Mp4Writer(path, fps)
    try:
        for t, frame in enumerate(frames):
            writer.add(np.concatenate([frame, panel.draw(min(t, episode.length - 1))], axis=1))
    finally:
        panel.close()
        writer.close()


def fan_chart(episode: Episode, path: str, title: str) -> dict:
    """The episode in one picture: the bands between symmetric quantiles of Z(s_t, a_t) over the steps,
    Q, and the realised return G_t; the coverage shares in the title. Returns the shares."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shares = coverage(episode.atoms, episode.weights, episode.returns)
    steps = np.arange(episode.length)
    fig, ax = plt.subplots(figsize=(8, 3.6))
    for band, alpha in zip(sorted(BANDS, reverse=True), (0.2, 0.4)):
        low, high = staircase_quantiles(episode.atoms, episode.weights, band_levels(band)).T
        ax.fill_between(steps, low, high, color="C0", alpha=alpha, lw=0, step="mid",
                        label=f"central {band:.0%} of Z(s_t, a_t)")
    ax.plot(steps, episode.q, color="C0", lw=1, label="Q(s_t, a_t)")
    ax.plot(steps, episode.returns, color="C3", lw=1.2, label="return that followed, G_t")
    ax.set_xlabel("step t of the episode")
    ax.set_ylabel("discounted return")
    share_text = ", ".join(f"{band:.0%} band {shares[band]:.0%}" for band in BANDS)
    ax.set_title(f"{title}\nsteps whose return fell inside: {share_text}", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return shares
