"""Same seed, same outputs: the check that a refactor changed no behaviour, bit for bit.

    python bench/experiments/same_outputs.py make runs/same_before --tree /tmp/before   # the old code's outputs
    python bench/experiments/same_outputs.py make runs/same_after                      # this tree's
    python bench/experiments/same_outputs.py compare runs/same_before runs/same_after

A change of default is checked the same way, the old default given to the new tree with `--also
KEY=VALUE` (to `make` and to `compare`, for every run of a script that has the flag, but a setting
that sets it itself): FQF's `--target-atom-weights` (equal until issue 47, width since) as

    python bench/experiments/same_outputs.py make runs/same_before --tree /tmp/before --algos td3_fqf sac_fqf
    python bench/experiments/same_outputs.py make runs/same_after --algos td3_fqf sac_fqf --also target_atom_weights=equal
    python bench/experiments/same_outputs.py compare runs/same_before runs/same_after --also target_atom_weights=equal

`make` runs every script of a tree (its algos/) eagerly on the CPU (--no-compile, one thread, seed
3) on Pendulum-v1 for 600 steps in each setting of SETTINGS: plain, --risk cvar, all four noise
flags, and the scripts' own variants (IQN --fraction-sampling per-row, FQF --target-atom-weights
width and --target-fractions shared: `--settings` leaves out what an older tree lacks); calibration is on (2 rollouts at each of 3 evaluations). It also keeps, per script, the
checkpoint the plain run wrote at step 300 (`__resume` folders) and resumes it (`__resumed`: a
resumed run starts a new episode, so it is not the run that never stopped). `compare` also resumes
the first folder's checkpoints with the second tree's code (`--tree-b`, default this one) and asks
for the first folder's `__resumed` outputs: an old checkpoint still resumes, to the same run. It checks eval.csv (step, mean and std of the return; wall time
differs), calibration.csv (every column) and every TensorBoard scalar but charts/SPS, value by value,
and prints one line per run; it exits 1 if any differs.
"""

import argparse
import csv
import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ALGOS = ["td3_qr", "sac_qr", "td3_iqn", "sac_iqn", "td3_fqf", "sac_fqf"]
BASE = dict(env="Pendulum-v1", total_timesteps=600, learning_starts=100, eval_freq=200, eval_episodes=1,
            calibration_episodes=2, hidden_dim=32, batch_size=32, n_quantiles=5, seed=3, threads=1,
            log_freq=50, checkpoint_freq=300)
NOISE = dict(reward_noise=0.5, action_noise=0.1, sticky_actions=0.1, obs_noise=0.05)
SETTINGS = {
    "plain": ({}, ALGOS),
    "cvar": (dict(risk="cvar"), ALGOS),
    "noise": (NOISE, ALGOS),
    "perrow": (dict(fraction_sampling="per-row"), ["td3_iqn", "sac_iqn"]),
    "width": (dict(target_atom_weights="width"), ["td3_fqf", "sac_fqf"]),
    "shared": (dict(target_fractions="shared"), ["td3_fqf", "sac_fqf"]),  # since 8b306c8 (issue 37)
}
# runs the script as `python algos/X.py`, with checkpoint.pt kept at the end (a finished run deletes it)
KEEP_CHECKPOINT = ("import os, runpy, sys; remove = os.remove; "
                   "os.remove = lambda p: None if str(p).endswith('checkpoint.pt') else remove(p); "
                   "sys.argv = sys.argv[1:]; sys.path.insert(0, os.path.dirname(sys.argv[0])); "
                   "runpy.run_path(sys.argv[0], run_name='__main__')")


ALSO = {}  # --also: KEY -> VALUE, given to every run whose script has the flag (but where a setting sets it)


def flags(args: dict, tree: Path = None, algo: str = None) -> list:
    if tree is not None:
        script = (tree / "algos" / f"{algo}.py").read_text()
        args = {**{k: v for k, v in ALSO.items() if f"    {k}:" in script}, **args}
    out = ["--no-compile", "--no-progress", "--no-cuda"]
    for key, value in args.items():
        out += [f"--{key.replace('_', '-')}", str(value)]
    return out


def run(tree: Path, algo: str, argv: list, keep_checkpoint=False):
    script = str(tree / "algos" / f"{algo}.py")
    cmd = [sys.executable, "-c", KEEP_CHECKPOINT, script, *argv] if keep_checkpoint else [sys.executable, script, *argv]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tree)
    if proc.returncode != 0:
        raise SystemExit(f"error: {algo} {' '.join(argv)} failed:\n{proc.stderr[-2000:]}")


def keeps_last_checkpoint(tree: Path) -> bool:
    """Whether the tree's runs keep their last checkpoint when they finish (issue 38's --keep-checkpoint)."""
    return "keep_checkpoint" in (tree / "algos" / "utils" / "run.py").read_text()


def make(out: Path, tree: Path, algos: list, jobs: int, settings=None):
    out.mkdir(parents=True, exist_ok=True)
    tasks = []
    for setting, (extra, names) in SETTINGS.items():
        if settings and setting not in settings:
            continue
        for algo in (a for a in names if a in algos):
            name = f"{algo}__{setting}"
            shutil.rmtree(out / name, ignore_errors=True)  # a rerun's TensorBoard events must not add to old ones
            argv = flags(dict(BASE, **extra, output_dir=out.resolve(), run_name=name), tree, algo)
            if setting == "plain" and keeps_last_checkpoint(tree):  # the step-300 checkpoint is the one kept
                argv.append("--no-keep-checkpoint")
            tasks.append((algo, argv, setting == "plain"))
    with ThreadPoolExecutor(jobs) as pool:
        list(pool.map(lambda t: run(tree, *t), tasks))
    for algo in algos:  # the plain run's checkpoint at step 300, for `compare`'s resume
        plain = out / f"{algo}__plain"
        resume = out / f"{algo}__resume"
        shutil.rmtree(resume, ignore_errors=True)
        resume.mkdir()
        shutil.copy(plain / "checkpoint.pt", resume / "checkpoint.pt")
        shutil.copy(plain / "eval.csv", resume / "eval.csv")
        shutil.copy(plain / "calibration.csv", resume / "calibration.csv")
        os.remove(plain / "checkpoint.pt")
        resumed = out / f"{algo}__resumed"
        shutil.rmtree(resumed, ignore_errors=True)
        shutil.copytree(resume, resumed)
    with ThreadPoolExecutor(jobs) as pool:
        list(pool.map(lambda algo: run(tree, algo, flags(dict(BASE, output_dir=out.resolve(), run_name=f"{algo}__resumed"), tree, algo)
                                             + ["--resume"]), algos))
    print(f"{len(tasks)} runs and {len(algos)} resumed checkpoints in {out}")


def read_csv(path: Path, columns=None):
    with open(path, newline="") as f:
        rows = [row for row in csv.reader(f) if row]
    return [row[:columns] for row in rows] if columns else rows


def scalars(run_dir: Path) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"] if tag != "charts/SPS"}


def same(a: Path, b: Path) -> list:
    """What differs between two run folders (empty: the same)."""
    diffs = []
    if read_csv(a / "eval.csv", 3) != read_csv(b / "eval.csv", 3):
        diffs.append("eval.csv")
    if read_csv(a / "calibration.csv") != read_csv(b / "calibration.csv"):
        diffs.append("calibration.csv")
    sa, sb = scalars(a), scalars(b)
    diffs += [f"scalar {tag}" for tag in sorted(set(sa) | set(sb)) if sa.get(tag) != sb.get(tag)]
    return diffs


def compare(a: Path, b: Path, tree_b: Path) -> int:
    failed = 0
    names = sorted(p.name for p in a.iterdir() if p.is_dir() and not p.name.endswith(("__resume", "__resumed_from_a")))
    for name in names:
        diffs = same(a / name, b / name) if (b / name).is_dir() else ["missing"]
        failed += bool(diffs)
        print(f"{name:24s} {'same' if not diffs else 'DIFFERS: ' + ', '.join(diffs)}")
    for resume in sorted(p for p in a.iterdir() if p.name.endswith("__resume")):  # a's checkpoint, b's code
        algo = resume.name.split("__")[0]
        target = b / f"{algo}__resumed_from_a"
        shutil.rmtree(target, ignore_errors=True)
        shutil.copytree(resume, target)
        run(tree_b, algo, flags(dict(BASE, output_dir=b.resolve(), run_name=target.name), tree_b, algo) + ["--resume"])
        diffs = same(a / f"{algo}__resumed", target)
        failed += bool(diffs)
        print(f"{target.name:24s} {'same' if not diffs else 'DIFFERS: ' + ', '.join(diffs)}")
    print("all the same" if not failed else f"{failed} differ")
    return 1 if failed else 0


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    m = sub.add_parser("make")
    m.add_argument("out", type=Path)
    m.add_argument("--tree", type=Path, default=ROOT, help="the source tree whose algos/ runs (default: this one)")
    m.add_argument("--algos", nargs="+", default=ALGOS)
    m.add_argument("--jobs", type=int, default=2)
    m.add_argument("--settings", nargs="+", choices=list(SETTINGS), help="only these settings (default: all)")
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    c.add_argument("--tree-b", type=Path, default=ROOT, help="the tree that resumes a's checkpoints (default: this one)")
    for p in (m, c):
        p.add_argument("--also", nargs="+", default=[], metavar="KEY=VALUE",
                       help="flags given to every run of a script that has them (an old default, after it changed)")
    args = parser.parse_args()
    for item in args.also:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--also {item}: KEY=VALUE")
        ALSO[key.replace("-", "_")] = value
    if args.command == "make":
        make(args.out, args.tree.resolve(), args.algos, args.jobs, args.settings)
    else:
        sys.exit(compare(args.a, args.b, args.tree_b.resolve()))


if __name__ == "__main__":
    main()
