"""Watch and reuse a trained agent: K deterministic episodes of a run's model.pt, optionally as MP4.

    python algos/evaluate.py runs/<run> --episodes 5
    python algos/evaluate.py runs/<run>/model.pt --video videos/

RUN is a run folder (it holds model.pt and config.json) or a model.pt. The actor is rebuilt with
the `Actor` class of the script that trained it (model.pt names it: "algo"), imported from
algos/<algo>.py, so no network is copied here; the environment is the scripts' `make_env`, the
actions the actor's `act` and `to_env_action`, the episodes those of the scripts' `evaluate`
(deterministic, until terminated or truncated), all three from utils/envs.py, which every script
runs. The environment id is config.json's when the folder has one, else model.pt's; a run of a
stochastic task (tasks/stochastic.py's NOISE_FLAGS: --reward-noise, --action-noise,
--sticky-actions, --obs-noise) is evaluated on the same noisy task, its noise seeded as the run's
evaluations were.

Seeds: the script's train() resets its evaluation environment once, with seed + 10000, before
training, and then evaluates with unseeded resets. This script does the same with --seed S (reset
once with S + 10000, then K unseeded episodes); the default S is the run's own --seed (config.json,
else 1, the scripts' default). So the default episodes are those of the run's first evaluation:
for a run whose only evaluation was its last one, the return printed here is the one eval.csv's
last row holds (computed on the CPU; a GPU-trained run's eval.csv came from GPU arithmetic, which
--cuda repeats).

Video: --video DIR writes one MP4 per episode (<algo>-episode-<i>.mp4, one frame after the reset
and one per step; utils.video, through imageio-ffmpeg's own ffmpeg binary) of an environment made
with render_mode="rgb_array" (PyBullet renders with its CPU renderer, headless), which
utils.envs.make_env passes to gym.make: the recorded environment is the one the script trains on,
with its checks and wrappers. Pendulum-v1 and the other classic-control tasks render with pygame (in
requirements.txt; offscreen: SDL's dummy video driver, no display needed).

What the critic believes (utils/distribution.py): --distribution, with --video, draws beside each
frame a panel of the critic's return distribution Z(s_t, a_t) (its staircase quantile function, Q)
and the discounted return that actually followed from that step; --distribution-plot FILE.png draws
the first episode as a fan chart (bands between symmetric quantiles of Z over the steps, Q, the
return) and prints the share of steps whose return fell inside the central 50% and 90% bands. The
critic predicts the return of the policy its target describes, so with either flag the episodes are
acted by that policy (SAC: the stochastic actor, the return with its -alpha log pi terms; TD3: the
target actor with its smoothing noise; torch seeded with SEED), not the deterministic actor, and the
rollout goes on past a time limit, unrecorded, to finish the returns, as calibration's does.

    python algos/evaluate.py runs/<run> --episodes 1 --video videos/ --distribution --distribution-plot fan.png

Bad input (no model.pt, a corrupt one, an unknown algorithm, --episodes below 1, --distribution
without --video, a plot path in a folder that does not exist, a model.pt made before it carried what
the pictures need) stops with one line `error: ...` on stderr and exit status 2.
"""

import argparse
import importlib.util
import json
import math
import re
import sys
from pathlib import Path

ALGOS_DIR = Path(__file__).resolve().parent
if str(ALGOS_DIR) not in sys.path:  # tasks/ and utils/, and the scripts' own imports of them, however
    sys.path.insert(0, str(ALGOS_DIR))  # this file is loaded (bench/experiments/risk_choice.py loads it by path)

from tasks.stochastic import NOISE_FLAGS  # noqa: E402

EVAL_SEED_OFFSET = 10_000  # train(): eval_env.reset(seed=args.seed + 10_000 + start_step)
DEFAULT_RUN_SEED = 1  # the scripts' Args.seed
MODEL_KEYS = ["algo", "env", "obs_dim", "act_dim", "hidden_dim", "actor"]


class UserError(Exception):
    """A mistake in the input: reported as one line, exit status 2, no traceback."""


class OneLineParser(argparse.ArgumentParser):
    def error(self, message):  # argparse's usage + error would be two lines
        raise UserError(message)


def parse_args(argv):
    p = OneLineParser(prog="evaluate.py", description=__doc__.split("\n")[0],
                      formatter_class=argparse.RawDescriptionHelpFormatter,
                      epilog="Seeds: " + __doc__.split("Seeds: ")[1].split("\n\n")[0].replace("\n", " "))
    p.add_argument("run", metavar="RUN", help="a run folder (with model.pt) or a model.pt file")
    p.add_argument("--episodes", type=int, default=5, help="deterministic episodes (default: 5)")
    p.add_argument("--video", metavar="DIR", help="record each episode as DIR/<algo>-episode-<i>.mp4")
    p.add_argument("--distribution", action="store_true",
                   help="with --video: beside each frame, the critic's return distribution at that step's (s, a) "
                        "and the return that followed (the episodes acted by the policy the critic's target describes)")
    p.add_argument("--distribution-plot", metavar="FILE", type=Path,
                   help="the first episode as a fan chart of the critic's quantiles over the steps, with the return "
                        "that followed (a PNG); prints the share of steps inside the central 50%% and 90%% bands")
    p.add_argument("--seed", type=int, default=None,
                   help="the evaluation environment is reset once with SEED + 10000 before the episodes, "
                        "as train() does; default: the run's --seed (config.json), which gives the "
                        "episodes of the run's first evaluation")
    p.add_argument("--cuda", action=argparse.BooleanOptionalAction, default=False,
                   help="act on the GPU when there is one (default: off; one observation at a time is "
                        "faster on the CPU)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        raise UserError(f"--episodes must be at least 1, got {args.episodes}")
    if args.distribution and not args.video:
        raise UserError("--distribution draws beside the video's frames: give --video DIR too (or --distribution-plot FILE)")
    if args.distribution_plot is not None and not args.distribution_plot.resolve().parent.is_dir():
        raise UserError(f"--distribution-plot: no folder {str(args.distribution_plot.parent)!r} to write {args.distribution_plot.name!r} into")
    return args


def find_model(run: str):
    """(model.pt path, config.json contents or None) of RUN."""
    path = Path(run)
    if path.is_dir():
        model_path = path / "model.pt"
        if not model_path.is_file():
            raise UserError(f"{str(path)!r} holds no model.pt (a run writes it at its first evaluation)")
    elif path.is_file():
        model_path = path
    else:
        raise UserError(f"no such run folder or model file: {run!r}")
    config_path = model_path.parent / "config.json"
    config = None
    if config_path.is_file():
        try:
            with open(config_path) as f:
                config = json.load(f)
        except (OSError, ValueError) as e:
            raise UserError(f"cannot read {str(config_path)!r}: {e}") from None
    return model_path, config


def load_model(model_path: Path) -> dict:
    import torch

    try:
        model = torch.load(model_path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file fails in zipfile, pickle or torch, each its own way
        first = str(e).splitlines()[0][:160] if str(e).strip() else ""
        raise UserError(f"cannot load {str(model_path)!r}, not a model.pt of these scripts or a damaged one "
                        f"({type(e).__name__}: {first})") from None
    if not isinstance(model, dict) or any(key not in model for key in MODEL_KEYS):
        have = sorted(model) if isinstance(model, dict) else type(model).__name__
        raise UserError(f"{str(model_path)!r} is not a model.pt of these scripts: it needs the keys "
                        f"{', '.join(MODEL_KEYS)}; it has {have}")
    return model


def load_script(algo):
    """algos/<algo>.py as a module (its run is under __main__, so importing it trains nothing), with
    the algos folder on sys.path: the scripts import utils.* and tasks.* from it."""
    path = ALGOS_DIR / f"{algo}.py"
    if not isinstance(algo, str) or not re.fullmatch(r"[a-z0-9_]+", algo) or algo == "evaluate" or not path.is_file():
        known = sorted(p.stem for p in ALGOS_DIR.glob("*.py") if p.stem != "evaluate")
        raise UserError(f"unknown algorithm {algo!r} in model.pt: no algos/{algo}.py (known: {', '.join(known)})")
    if str(ALGOS_DIR) not in sys.path:
        sys.path.insert(0, str(ALGOS_DIR))
    spec = importlib.util.spec_from_file_location(f"algos_{algo}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up here
    spec.loader.exec_module(module)
    if not hasattr(module, "Actor"):
        raise UserError(f"algos/{algo}.py has no Actor: it is not one of the training scripts")
    return module


def make_env(env_id: str, video_dir, config=None):
    """utils.envs.make_env, the scripts' own, with the run's stochastic-task flags (NOISE_FLAGS'
    values in config.json: --reward-noise, ...); with a video folder it renders rgb_array frames."""
    from utils.checks import UserError as ScriptError
    from utils.envs import make_env as make_script_env

    noise = {name: (config or {}).get(name, 0.0) for name in NOISE_FLAGS}
    try:
        return make_script_env(env_id, render_mode=None if video_dir is None else "rgb_array", **noise)
    except ScriptError as e:
        raise UserError(str(e)) from None


def run_episodes(actor, env, episodes: int, seed: int, device, video_dir=None, algo=""):
    """[(return, length)] of `episodes` deterministic episodes after one reset with seed + 10000."""
    import gymnasium as gym
    import torch

    from utils.envs import to_env_action
    from utils.video import EpisodeVideos

    env.reset(seed=seed + EVAL_SEED_OFFSET)  # train()'s one seeded reset, then unseeded ones
    if video_dir is not None:  # wrapped after the seeded reset, so that reset is no 1-frame video of its own
        env = EpisodeVideos(env, str(video_dir), trigger=lambda episode: True, name_prefix=algo)
    results = []
    try:
        for _ in range(episodes):
            obs, _ = env.reset()
            done, total, length = False, 0.0, 0
            while not done:
                with torch.no_grad():
                    action = actor.act(torch.as_tensor(obs, dtype=torch.float32, device=device)).cpu().numpy()
                obs, reward, terminated, truncated, _ = env.step(to_env_action(action, env.action_space))
                total += float(reward)
                length += 1
                done = terminated or truncated
            results.append((total, length))
    except gym.error.DependencyNotInstalled as e:
        env.close()
        raise UserError(f"--video cannot render this environment: {str(e).splitlines()[0]}") from None
    env.close()
    return results


def run_distribution_episodes(script, model, env, args, seed, device, video_dir, algo, env_id):
    """Episodes acted by the target policy, with the critic's Z(s_t, a_t) at every step (utils/distribution.py):
    the MP4s with their panels (--distribution), the first episode's fan chart (--distribution-plot)."""
    import torch

    from utils import distribution as dist

    try:
        critic_distribution, target_policy = dist.distribution_hooks(script, algo, model, device)
    except dist.MissingModelField as e:
        raise UserError(f"the model.pt of {algo} lacks {e}, which the distribution pictures need (it was made "
                        f"before model.pt carried them): train it again, or --resume it to an evaluation") from None
    except (RuntimeError, TypeError, KeyError) as e:
        raise UserError(f"the critic in model.pt does not fit {algo}'s: {str(e).splitlines()[0][:200]}") from None
    env.reset(seed=seed + EVAL_SEED_OFFSET)  # as run_episodes
    torch.manual_seed(seed)  # the target policy's noise
    record = args.distribution and video_dir is not None
    if record:
        video_dir.mkdir(parents=True, exist_ok=True)
    fps = env.metadata.get("render_fps", 30)
    results = []
    for i in range(args.episodes):
        episode = dist.act_episode(env, critic_distribution, target_policy, model["gamma"], device, render=record)
        if record:
            dist.write_distribution_video(episode, str(video_dir / f"{algo}-episode-{i}.mp4"), fps, algo)
        if i == 0 and args.distribution_plot is not None:
            one_atom = episode.atoms.shape[1] == 1
            title = (f"{algo} on {env_id}: Z(s_t, a_t) over one episode, acted by the policy its target describes"
                     + (" (an expected-value critic: Q alone)" if one_atom else ""))
            shares = dist.fan_chart(episode, str(args.distribution_plot), title)
            if not one_atom:
                print("episode 0: the return fell inside the central " +
                      ", ".join(f"{band:.0%} band at {share:.1%} of the {episode.length} steps" for band, share in shares.items()))
            print(f"fan chart in {args.distribution_plot}")
        episode.frames = None
        results.append((episode.env_return, episode.length))
    env.close()
    print("(episodes acted by the policy the critic's target describes, not the deterministic actor)")
    return results


def main(argv=None) -> int:
    try:
        args = parse_args(sys.argv[1:] if argv is None else argv)
        model_path, config = find_model(args.run)
        model = load_model(model_path)
        algo = model["algo"]
        script = load_script(algo)
        env_id = (config or {}).get("env") or model["env"]
        seed = args.seed if args.seed is not None else int((config or {}).get("seed", DEFAULT_RUN_SEED))

        import torch

        device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
        # train() builds Actor(obs_dim, act_dim, hidden_dim) with the script's default activation
        actor = script.Actor(model["obs_dim"], model["act_dim"], model["hidden_dim"])
        try:
            actor.load_state_dict(model["actor"])
        except (RuntimeError, TypeError, AttributeError) as e:
            raise UserError(f"the actor in {str(model_path)!r} does not fit {algo}'s Actor: "
                            f"{str(e).splitlines()[0][:200]}") from None
        actor.to(device).eval()

        video_dir = Path(args.video) if args.video else None
        env = make_env(env_id, video_dir, config)
        if env.observation_space.shape != (model["obs_dim"],) or env.action_space.shape != (model["act_dim"],):
            env.close()
            raise UserError(f"{env_id} has observations {env.observation_space.shape} and actions "
                            f"{env.action_space.shape}; the model was trained on {model['obs_dim']} and {model['act_dim']}")
        if args.distribution or args.distribution_plot is not None:
            results = run_distribution_episodes(script, model, env, args, seed, device, video_dir, algo, env_id)
        else:
            results = run_episodes(actor, env, args.episodes, seed, device, video_dir, algo)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130

    for i, (total, length) in enumerate(results):
        print(f"episode {i}: return {total:.4f}, length {length}")
    returns = [total for total, _ in results]
    mean = sum(returns) / len(returns)
    std = math.sqrt(sum((r - mean) ** 2 for r in returns) / len(returns))  # ddof=0, as eval.csv's np.std
    print(f"{algo} on {env_id}, seed {seed}: mean return over {len(returns)} episode{'s' if len(returns) != 1 else ''} {mean:.4f} +- {std:.4f}")
    if video_dir is not None:
        print(f"videos in {video_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
