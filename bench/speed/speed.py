"""Steps per second of the six scripts (and, with --peers, of SB3 SAC/TD3 and sb3-contrib TQC).

    ./benchmark.sh --speed [--env HopperBulletEnv-v0] [--n-quantiles "7 51 100"] [--modes "compiled eager"] [--peers]
        [-- --threads 1 ...]

Each configuration trains for `--warmup` updates after `--learning-starts` random steps, then the
rate is measured over the next `--measure` steps: environment step, acting and one update each, no
evaluation and no calibration rollouts (--calibration-episodes 0). The scripts run one at a time,
each in its own process, with the threads torch gives them (so every row sees the same machine) and
the flags after `--` (`-- --threads 1`: one thread each, as the sweeps' runs); the peers on the
scripts' device (the GPU where there is one, unless --no-cuda is passed to the scripts). --modes
"compiled eager" times each script with --compile and with --no-compile (a row each); a compiled run
that fell back to eager, or whose update was not captured as a CUDA graph, says so in its row (from
the script's warnings), never passing for a compiled speed. Prints a Markdown table; --output also
writes it (and the numbers as JSON beside it).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
ALGOS = ["td3_qr", "td3_iqn", "td3_fqf", "sac_qr", "sac_iqn", "sac_fqf"]


def sps_between(run_dir: str, first: int, last: int) -> float:
    """Steps/s between two steps, from the cumulative charts/SPS the scripts log every 100 steps."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    sps = {e.step: e.value for e in acc.Scalars("charts/SPS")}
    t_first, t_last = first / sps[first], last / sps[last]  # seconds since the start at each step
    return (last - first) / (t_last - t_first)


MODE_FLAGS = {"compiled": ["--compile"], "eager": ["--no-compile"]}


def fallback_note(stderr: str) -> str:
    """What a compiled run's warnings say went wrong ("" when nothing): utils.compile warns at a
    fallback to eager and at a CUDA graph it could not capture."""
    notes = []
    if "--compile failed" in stderr:
        notes.append("FALLBACK to eager")
    if "as a CUDA graph failed" in stderr:
        notes.append("NOT CAPTURED as a CUDA graph")
    return ", ".join(notes)


def time_script(algo, env, n, learning_starts, warmup, measure, extra):
    """Steps/s of one script and what its warnings said of compiling -> (steps/s, note); nan when it failed."""
    with tempfile.TemporaryDirectory() as tmp:
        first = learning_starts + warmup
        last = first + measure
        calibration = [] if any(a.startswith("--calibration-episodes") for a in extra) else ["--calibration-episodes", "0"]
        cmd = [sys.executable, os.path.join(ROOT, "algos", f"{algo}.py"), "--env", env, "--n-quantiles", str(n),
               "--total-timesteps", str(last + 1), "--learning-starts", str(learning_starts),
               "--eval-freq", str(10**9), "--eval-episodes", "1", *calibration, "--no-progress", "--output-dir", tmp,
               "--run-name", "speed", *extra]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"{algo} N={n} failed:\n{proc.stderr[-2000:]}", file=sys.stderr)
            return float("nan"), "failed"
        return sps_between(os.path.join(tmp, "speed"), first, last), fallback_note(proc.stderr)


def scripts_device(extra) -> str:
    """The device the scripts train on with the extra flags they get: "cuda" where torch sees a GPU
    and --cuda (their default) holds, else "cpu". The peers run there too, so the rows compare."""
    import torch

    cuda_flags = [arg for arg in extra if arg in ("--cuda", "--no-cuda")]
    wants_cuda = not cuda_flags or cuda_flags[-1] == "--cuda"
    return "cuda" if wants_cuda and torch.cuda.is_available() else "cpu"


def time_peer(name, env_id, n, learning_starts, warmup, measure, device):
    """SB3 SAC / TD3 or sb3-contrib TQC (2 critics, nothing truncated), same sizes as ours, on `device`."""
    import gymnasium as gym
    import torch

    if "Bullet" in env_id:  # only the Bullet tasks need pybullet (a GPU node may lack it)
        import pybullet_envs_gymnasium  # noqa: F401
    from stable_baselines3.common.callbacks import BaseCallback

    first = learning_starts + warmup
    last = first + measure

    class Clock(BaseCallback):
        times = {}

        def _on_step(self):
            if self.num_timesteps in (first, last):
                self.times[self.num_timesteps] = time.perf_counter()
            return self.num_timesteps < last

    kwargs = dict(learning_starts=learning_starts, batch_size=256, verbose=0, device=device,
                  policy_kwargs=dict(net_arch=[256, 256], activation_fn=torch.nn.Tanh))
    env = gym.make(env_id)
    if name == "sb3_sac":
        from stable_baselines3 import SAC as Algo
    elif name == "sb3_td3":
        from stable_baselines3 import TD3 as Algo
    else:
        from sb3_contrib import TQC as Algo
        kwargs["top_quantiles_to_drop_per_net"] = 0
        kwargs["policy_kwargs"].update(n_quantiles=n, n_critics=2)
    model = Algo("MlpPolicy", env, **kwargs)
    clock = Clock()
    model.learn(total_timesteps=last + 1, callback=clock)
    return (last - first) / (clock.times[last] - clock.times[first])


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="HopperBulletEnv-v0")
    p.add_argument("--algos", default=" ".join(ALGOS))
    p.add_argument("--n-quantiles", default="7 51 100")
    p.add_argument("--modes", default="", help='"compiled", "eager" or both: a row per script and mode '
                   "(default: one row, with the scripts' default, --compile, or the flags passed through)")
    p.add_argument("--learning-starts", type=int, default=1000)
    p.add_argument("--warmup", type=int, default=1000, help="updates before the measurement (with --learning-starts, a multiple of 100)")
    p.add_argument("--measure", type=int, default=2000, help="steps measured (a multiple of 100)")
    p.add_argument("--peers", action="store_true", help="also time SB3 SAC/TD3 and sb3-contrib TQC")
    p.add_argument("--peer-measure", type=int, default=300, help="steps measured for the peers")
    p.add_argument("--output", help="also write the Markdown table to this file")
    args, extra = p.parse_known_args()
    if extra[:1] == ["--"]:  # benchmark.sh's way of passing flags to every script: -- then the flags
        extra = extra[1:]
    if (args.learning_starts + args.warmup) % 100 or args.measure % 100:
        p.error("--learning-starts + --warmup and --measure must be multiples of 100 (the SPS logging interval)")
    ns = [int(n) for n in args.n_quantiles.split()]
    algos = args.algos.split()
    modes = args.modes.split()
    if any(mode not in MODE_FLAGS for mode in modes):
        p.error(f"--modes takes {' and '.join(MODE_FLAGS)}, got {args.modes!r}")
    device = scripts_device(extra)
    rows, notes = {}, {}  # (label, n) -> steps/s; -> what went wrong in compiling ("" when nothing)
    labels = [(f"{algo} ({mode})" if modes else algo, algo, MODE_FLAGS[mode] if modes else [])
              for mode in (modes or [None]) for algo in algos]  # every script compiled first, then eager
    for label, algo, mode_flags in labels:
        for n in ns:
            sps, note = time_script(algo, args.env, n, args.learning_starts, args.warmup, args.measure, extra + mode_flags)
            rows[(label, n)], notes[(label, n)] = sps, note
            print(f"{label} N={n}: {sps:.1f} steps/s" + (f" ({note})" if note else ""), file=sys.stderr, flush=True)
    peers = {}
    if args.peers:
        try:
            import sb3_contrib  # noqa: F401
            import stable_baselines3  # noqa: F401
        except ImportError:
            print("--peers: stable-baselines3 and sb3-contrib are not installed "
                  "(pip install stable-baselines3==2.9.2 sb3-contrib==2.9.2); skipping them", file=sys.stderr)
        else:
            for name in ["sb3_td3", "sb3_sac"]:
                peers[name] = time_peer(name, args.env, 0, args.learning_starts, args.warmup, args.peer_measure, device)
                print(f"{name}: {peers[name]:.1f} steps/s", file=sys.stderr, flush=True)
            for n in ns:
                peers[f"tqc N={n}"] = time_peer("tqc", args.env, n, args.learning_starts, args.warmup, args.peer_measure,
                                                device)
                print(f"tqc N={n}: {peers[f'tqc N={n}']:.1f} steps/s", file=sys.stderr, flush=True)

    lines = [f"Steps/s on {args.env}, {device} (env step + acting + one update; batch 256, 2x256 networks, 2 critics)", "",
             "| script | " + " | ".join(f"N = {n}" for n in ns) + " |", "|---|" + "---|" * len(ns)]
    cell = lambda key: f"{rows[key]:.1f}" + (f" ({notes[key]})" if notes[key] else "")  # noqa: E731
    for label, _, _ in labels:
        lines.append(f"| {label} | " + " | ".join(cell((label, n)) for n in ns) + " |")
    if peers:
        lines += ["", "| peer | steps/s |", "|---|---|"] + [f"| {k} | {v:.1f} |" for k, v in peers.items()]
    table = "\n".join(lines)
    print(table)
    if args.output:
        with open(args.output, "w") as f:
            f.write(table + "\n")
        with open(os.path.splitext(args.output)[0] + ".json", "w") as f:
            json.dump({"scripts": {f"{a} N={n}": v for (a, n), v in rows.items()},
                       "notes": {f"{a} N={n}": v for (a, n), v in notes.items() if v}, "peers": peers}, f, indent=2)


if __name__ == "__main__":
    main()
