"""The three fraction strategies side by side: several runs' quantile functions at the same states.

    python bench/experiments/quantile_functions.py RUN [RUN ...] --out FILE.png [--states 4] [--seed S]

Each RUN is a run folder (or its model.pt) of one task, for example sac_qr, sac_iqn and sac_fqf of one
seed. One evaluation episode of the first run (its deterministic actor, the environment reset as
algos/evaluate.py resets it, with --seed + 10000; default seed: the first run's) gives the states:
--states of them, evenly spaced over the episode (the first is the start state). At each state s
every run's critic is read at (s, its own deterministic action) with the scripts' calibration hook
(utils/distribution.py rebuilds it from model.pt), and drawn on that state's axes as its staircase
quantile function F^-1(tau); FQF's learned fractions tau_1..tau_{N-1} are marked on its staircase, and
each run's Q is printed beside its name. What each critic believes of the same state: the paper's
question, whether where the fractions sit changes what is learned, as a picture.

Prints one line per run and state: its Q and quantiles. Bad input (no run, runs of different tasks,
a model.pt without the critic's fields, an output folder that does not exist) stops with one line
`error: ...` and exit status 2.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, str(ROOT))
from bench.errors import UserError  # noqa: E402
from bench.paths import load_algo  # noqa: E402


def load_run(evaluate, run: str, device):
    """(name, algo, env id, seed, model, actor, critic_distribution) of one run folder or model.pt."""
    from utils import distribution as dist

    try:
        model_path, config = evaluate.find_model(run)
        model = evaluate.load_model(model_path)
        script = evaluate.load_script(model["algo"])
    except evaluate.UserError as e:
        raise UserError(str(e)) from None
    algo = model["algo"]
    actor = script.Actor(model["obs_dim"], model["act_dim"], model["hidden_dim"])
    actor.load_state_dict(model["actor"])
    try:
        critic_distribution, _ = dist.distribution_hooks(script, algo, model, device, policy=False)
    except dist.MissingModelField as e:
        raise UserError(f"the model.pt of {run!r} lacks {e}, which the critic needs") from None
    env_id = (config or {}).get("env") or model["env"]
    seed = int((config or {}).get("seed", evaluate.DEFAULT_RUN_SEED))
    name = f"{algo} (seed {seed})"
    return name, algo, env_id, seed, model, actor.eval(), critic_distribution, config


def episode_states(evaluate, env, actor, seed: int, n_states: int):
    """The observations of one deterministic episode of `actor` after evaluate.py's seeded reset, and
    the n_states of them chosen, evenly spaced from the start state: (all (T, obs), chosen steps)."""
    import torch

    from utils.envs import to_env_action

    env.reset(seed=seed + evaluate.EVAL_SEED_OFFSET)
    obs, _ = env.reset()
    observations, done = [], False
    while not done:
        observations.append(np.asarray(obs, np.float32))
        with torch.no_grad():
            action = actor.act(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        obs, _, terminated, truncated, _ = env.step(to_env_action(action, env.action_space))
        done = terminated or truncated
    steps = np.unique(np.linspace(0, len(observations) - 1, n_states).round().astype(int))
    return np.stack(observations), steps


def draw(out: Path, runs, steps, readings, env_id: str, episode_length: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from utils.distribution import staircase_xy

    fig, axes = plt.subplots(1, len(steps), figsize=(3.6 * len(steps), 3.6), squeeze=False)
    for col, step in enumerate(steps):
        ax = axes[0, col]
        for k, (name, algo, *_rest) in enumerate(runs):
            atoms, weights, q = readings[k][col]
            xs, ys = staircase_xy(atoms, weights)
            ax.step(xs, ys, where="pre", color=f"C{k}", lw=1.5, label=f"{name}: Q {q:.1f}")
            if "fqf" in algo:  # the learned fractions (the ends of its steps), as ticks along the bottom
                ax.plot(xs[1:-1], np.zeros(len(xs) - 2), "|", color=f"C{k}", ms=14, mew=2,
                        transform=ax.get_xaxis_transform(), clip_on=False)
        ax.set_title(f"state at step {step} of {episode_length}", fontsize=9)
        ax.set_xlabel("fraction tau")
        ax.set_xlim(0, 1)
        if col == 0:
            ax.set_ylabel("return quantile F^-1(tau)")
        ax.legend(fontsize=6, loc="upper left")
    fig.suptitle(f"{env_id}: each critic's Z(s, a) at the same states, a its own deterministic action "
                 f"(ticks on the axis: FQF's learned fractions)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folders (or model.pt files) of one task")
    p.add_argument("--out", type=Path, required=True, help="the figure (a PNG)")
    p.add_argument("--states", type=int, default=4, help="states of the episode to read the critics at (default: 4)")
    p.add_argument("--seed", type=int, default=None, help="the episode's seed (default: the first run's)")
    args = p.parse_args(argv)
    try:
        if args.states < 1:
            raise UserError(f"--states must be at least 1, got {args.states}")
        if not args.out.resolve().parent.is_dir():
            raise UserError(f"--out: no folder {str(args.out.parent)!r} to write {args.out.name!r} into")
        import torch

        evaluate = load_algo("evaluate")
        device = torch.device("cpu")
        runs = [load_run(evaluate, run, device) for run in args.runs]
        envs = {env_id for _, _, env_id, *_ in runs}
        if len(envs) > 1:
            raise UserError(f"the runs are of different tasks ({', '.join(sorted(envs))}): give runs of one")
        name, algo, env_id, seed, model, actor, _, config = runs[0]
        env = evaluate.make_env(env_id, None, config)
        observations, steps = episode_states(evaluate, env, actor, seed if args.seed is None else args.seed, args.states)
        env.close()
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    readings = []
    for name, algo, _, _, model, run_actor, critic_distribution, _ in runs:
        per_state = []
        for step in steps:
            obs = torch.as_tensor(observations[step])
            with torch.no_grad():
                atoms, weights, q = critic_distribution(obs, run_actor.act(obs))
            per_state.append((np.asarray(atoms, np.float64), np.asarray(weights, np.float64), q))
            print(f"{name} at step {step}: Q {q:.2f}, quantiles " + " ".join(f"{a:.1f}" for a in np.sort(atoms)[:: max(1, len(atoms) // 10)]))
        readings.append(per_state)
    draw(args.out, runs, steps, readings, env_id, len(observations))
    print(f"figure in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
