"""A stand-in for an algorithm's script, for tests/test_tune.py (`--algos fake --algos-dir tests/tune_fake`):
it takes the flags bench/tuning/tune.py gives a trial and writes what a script writes (config.json, eval.csv,
a checkpoint it resumes from, summary.json), in a fraction of a second and without torch.

Its returns are known in advance: a trial whose folder number is 2 mod 3 (trial_0002, trial_0005, ...)
scores -1000 at every evaluation, every other one -100 + 1000 * learning_rate. So a trial that starts
when five trials have finished and whose number is 2 mod 3 is below the median at once: pruned.
--delay: seconds per evaluation; --fail-at STEP: exit 1 at that step (a crashing script).
"""

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass


@dataclass
class Args:  # what bench/tuning/tune.py reads to check a search space: the flags and their defaults
    learning_rate: float = 1e-3
    delay: float = 0.05
    hidden_dim: int = 256


def main():
    p = argparse.ArgumentParser()
    for flag in ["--env", "--output-dir", "--run-name"]:
        p.add_argument(flag, required=True)
    for flag in ["--seed", "--total-timesteps", "--eval-freq", "--eval-episodes", "--threads", "--n-quantiles",
                 "--hidden-dim", "--fail-at"]:
        p.add_argument(flag, type=int)
    p.add_argument("--learning-rate", type=float, default=1e-3)
    p.add_argument("--delay", type=float, default=0.05)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    if args.learning_rate > 1:
        print("error: --learning-rate must be at most 1", file=sys.stderr)
        sys.exit(2)
    run_dir = os.path.join(args.output_dir, args.run_name)
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump({**vars(args), "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES")}, f)
    checkpoint = os.path.join(run_dir, "checkpoint.json")
    step = 0
    if args.resume and os.path.exists(checkpoint):
        with open(checkpoint) as f:
            step = json.load(f)["step"]
        print(f"resumed from step {step}")
    number = int(args.run_name.rsplit("_", 1)[1])
    value = -1000.0 if number % 3 == 2 else -100.0 + 1000.0 * args.learning_rate
    mode = "a" if step else "w"
    with open(os.path.join(run_dir, "eval.csv"), mode) as f:
        if not step:
            f.write("step,mean_return,std_return,wall_time\n")
        try:
            while step < args.total_timesteps:
                time.sleep(args.delay)
                step += args.eval_freq
                if args.fail_at is not None and step >= args.fail_at:
                    print("RuntimeError: the fake script fails here")
                    sys.exit(1)
                f.write(f"{step},{value:.4f},0.0,0.0\n")
                f.flush()
                with open(checkpoint + ".tmp", "w") as c:
                    json.dump({"step": step}, c)
                os.replace(checkpoint + ".tmp", checkpoint)
        except KeyboardInterrupt:
            print(f"interrupted at step {step}; checkpoint kept")
            sys.exit(130)
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump({"final_mean_return": value}, f)
    os.remove(checkpoint)


if __name__ == "__main__":
    main()
