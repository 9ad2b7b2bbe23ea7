"""SB3's own TD3 and SAC as peers of algos/td3.py and algos/sac.py: are the baselines fair? (issue 25)

    python bench/peers/sb3_peer.py --algo sac --env Pendulum-v1 --seed 1 --total-timesteps 20000 \
        --eval-freq 1000 --output-dir runs/sb3_pendulum

Trains stable_baselines3.TD3 / SAC (a benchmark-only dependency: pip install stable-baselines3, not
in requirements.txt) with the project's settings where SB3 has the same knob: two hidden layers of
256, 5000 uniform random steps first (SB3 draws them from the action space), batch 256, polyak 0.005,
gamma 0.99, one gradient step per environment step, the baselines' learning rates (SB3's defaults:
SAC 3e-4, TD3 1e-3), TD3's Gaussian exploration noise 0.1 (SB3 adds it to the action in the
normalised box, as the scripts do) with SB3's policy delay 2 and target noise 0.2 clipped at 0.5, SAC's entropy
coefficient tuned from 0.2 ("auto_0.2") towards -dim(A). Everything else is SB3's own (ReLU, its
initialisation, its log-std bounds). It evaluates like the scripts: every --eval-freq steps,
--eval-episodes deterministic episodes on a separate environment reset once with seed + 10000, and
writes the same eval.csv (step, mean_return, std_return, wall_time), config.json and summary.json
into OUTPUT_DIR/ENV__sb3_ALGO__s<seed>, so bench/plots/runs.py and the comparison read both alike.
"""

import argparse
import csv
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if ROOT not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, ROOT)
from bench.paths import algos_on_path  # noqa: E402

LEARNING_RATE = {"sac": 3e-4, "td3": 1e-3}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--algo", choices=["td3", "sac"], required=True)
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--total-timesteps", type=int, default=20000)
    p.add_argument("--eval-freq", type=int, default=1000)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--learning-starts", type=int, default=5000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--output-dir", default="runs/sb3")
    args = p.parse_args()
    try:
        import stable_baselines3 as sb3
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.noise import NormalActionNoise
    except ImportError:
        sys.exit("error: bench/peers/sb3_peer.py needs stable-baselines3, a benchmark-only peer: pip install stable-baselines3")
    import gymnasium as gym
    import torch

    algos_on_path()
    from utils.envs import make_env

    torch.set_num_threads(args.threads)
    run_dir = os.path.join(args.output_dir, f"{args.env.replace(':', '_').replace('/', '_')}__sb3_{args.algo}__s{args.seed}")
    os.makedirs(run_dir, exist_ok=True)
    env, eval_env = make_env(args.env), make_env(args.env)
    eval_env.reset(seed=args.seed + 10_000)
    space = env.action_space
    common = dict(learning_rate=LEARNING_RATE[args.algo], buffer_size=min(1_000_000, args.total_timesteps),
                  learning_starts=args.learning_starts, batch_size=256, tau=0.005, gamma=0.99, train_freq=1,
                  gradient_steps=1, policy_kwargs=dict(net_arch=[256, 256]), seed=args.seed, device="cpu", verbose=0)
    if args.algo == "sac":
        model = sb3.SAC("MlpPolicy", env, ent_coef="auto_0.2", **common)
    else:
        noise = NormalActionNoise(np.zeros(space.shape), 0.1 * np.ones(space.shape))  # SB3 adds it in [-1, 1]
        model = sb3.TD3("MlpPolicy", env, action_noise=noise, **common)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump({"algo": f"sb3_{args.algo}", "env": args.env, "seed": args.seed, "n_quantiles": None,
                   "total_timesteps": args.total_timesteps, "eval_freq": args.eval_freq,
                   "eval_episodes": args.eval_episodes, "sb3": sb3.__version__, **{k: v for k, v in common.items() if k != "policy_kwargs"},
                   "net_arch": [256, 256]}, f, indent=2)
    file = open(os.path.join(run_dir, "eval.csv"), "w", newline="")
    writer = csv.writer(file)
    writer.writerow(["step", "mean_return", "std_return", "wall_time"])
    start, last = time.time(), [float("nan"), float("nan")]

    def evaluate():
        returns = []
        for _ in range(args.eval_episodes):
            obs, _ = eval_env.reset()
            done, total = False, 0.0
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, _ = eval_env.step(action)
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
        return float(np.mean(returns)), float(np.std(returns))

    class Evaluation(BaseCallback):
        def _on_step(self):
            step = self.num_timesteps
            if step % args.eval_freq == 0 or step == args.total_timesteps:
                last[:] = evaluate()
                writer.writerow([step, f"{last[0]:.4f}", f"{last[1]:.4f}", f"{time.time() - start:.2f}"])
                file.flush()
            return True

    model.learn(total_timesteps=args.total_timesteps, callback=Evaluation())
    file.close()
    summary = {"final_mean_return": last[0], "final_std_return": last[1], "run_dir": run_dir,
               "steps": args.total_timesteps, "wall_time": time.time() - start, "algo": f"sb3_{args.algo}",
               "env": args.env, "n_quantiles": None, "seed": args.seed}
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(f"final evaluation: {last[0]:.2f} +- {last[1]:.2f}; outputs in {run_dir}")


if __name__ == "__main__":
    main()
