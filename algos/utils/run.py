"""The run machinery every script shares: its flags (RunArgs), its folder and outputs (Run), and main().

A script's `train(args)` reads, in order:

    check_args(args)                 the method's flags (the script's own)
    run = Run(args, __file__)        RunArgs' checks, the run folder, the environments, seeds, device
    ... networks, optimisers, buffer ...
    start_step = run.resume(modules, log_alpha=...)   checkpoint.pt into them (--resume); config.json,
                                     TensorBoard, eval.csv, W&B opened
    obs = run.start()                the first observations (a resumed run starts a new episode)
    with run:                        closes every output, even on an exception
        for step in range(start_step + 1, args.total_timesteps + 1):
            ...
            run.evaluate(step, actor)     at evaluation steps: eval.csv, TensorBoard, model.pt
            run.end_step(step)            steps/s, checkpoint.pt every --checkpoint-freq, progress
    return run.finish()              summary.json; checkpoint.pt of the last step kept

Outputs of a run folder: config.json, eval.csv, TensorBoard events, model.pt, checkpoint.pt (the
last one kept at the end, unless --no-keep-checkpoint), summary.json, calibration.csv/.png (utils.calibration), videos/ (--capture-video).
"""

import contextlib
import json
import os
import random
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from tasks.stochastic import NOISE_FLAGS
from utils import checks
from utils.checkpoint import (load_checkpoint, saved, open_resumed_csv, rng_state, save_atomic, set_capturable,
                              set_rng_state)
from utils.checks import UserError
from utils.envs import NonFiniteAction, check_renders, evaluate, make_env
from utils.naming import run_name
from utils.risk import check_risk, risk_parameter
from utils.tracking import start_tracking, track_new_videos
from utils.video import EpisodeVideos


@dataclass
class RunArgs:
    """The flags of a run that are not the method's; a script's Args adds the method's."""

    env: str = "HopperBulletEnv-v0"
    """gymnasium id of the environment (Box action space); `module:EnvId` imports module first"""
    seed: int = 1
    """seed of the run (python, numpy, torch, environment)"""
    total_timesteps: int = 1_000_000
    """environment steps of the whole run"""
    reward_noise: float = 0.0
    """a stochastic task: the reward plus N(0, SIGMA^2), in training and evaluation (0: off)"""
    action_noise: float = 0.0
    """a stochastic task: N(0, SIGMA^2) on the executed action, in the normalised box [-1, 1], clipped (0: off)"""
    sticky_actions: float = 0.0
    """a stochastic task: with probability P the previous action is executed again (Machado et al. 2018; 0: off)"""
    obs_noise: float = 0.0
    """a stochastic task: N(0, SIGMA^2) on every observation the agent sees (0: off)"""
    risk: str = "neutral"
    """neutral, cvar, wang, cpw or power: the distortion of fractions in the actor's objective Q_beta (neutral: Q)"""
    risk_param: Optional[float] = None
    """eta of --risk (default: the IQN paper's cvar 0.25, wang -0.75, cpw 0.71, power -2.0)"""
    eval_freq: int = 5000
    """evaluate every this many environment steps (the paper: 1000, as benchmark.sh passes; five Hopper
    episodes cost about half as much as 1000 training steps)"""
    eval_episodes: int = 5
    """deterministic episodes per evaluation"""
    calibration_episodes: int = 10
    """rollouts per evaluation that the critic's return distribution is compared with (0: off; see docs/features.md)"""
    calibration_freq: int = 0
    """calibrate at the evaluations at multiples of this many steps (0: at every evaluation), for long runs"""
    output_dir: str = "runs"
    """folder that holds the run folders"""
    run_name: Optional[str] = None
    """name of this run's folder (default: env__algo__N__seed__time)"""
    resume: bool = False
    """continue from the run folder's checkpoint.pt if there is one (needs --run-name); a finished run, with
    a larger --total-timesteps, continues from its last step"""
    keep_checkpoint: bool = True
    """keep checkpoint.pt (the last step's) when the run finishes, so that it can be continued
    (--no-keep-checkpoint: remove it; it holds the replay buffer, about 4 bytes x (2 obs + act + 2) a step)"""
    checkpoint_freq: int = 50_000
    """write checkpoint.pt (networks, optimisers, replay buffer, RNG states) every this many steps"""
    cuda: bool = True
    """use the GPU when there is one"""
    compile: bool = True
    """torch.compile the update functions; on a GPU each is then captured whole (forward, backward,
    optimiser step) as one CUDA graph (a one-off 30-90 s of compiling, then faster steps)"""
    threads: int = 0
    """torch CPU threads (0: torch's default, one per core)"""
    progress: bool = True
    """show a progress bar (only when stderr is a terminal)"""
    log_freq: int = 100
    """write training scalars and steps/s every this many environment steps"""
    capture_video: bool = False
    """record the first episode of every --video-freq-th evaluation as videos/eval-step<step>-episode-<k>.mp4"""
    video_freq: int = 10
    """with --capture-video, record every this many evaluations (a rendered Hopper frame costs ~30x a step)"""
    track: bool = False
    """log the run to Weights & Biases: config, every TensorBoard scalar, the videos (pip install -r requirements-track.txt)"""
    wandb_project_name: str = "distributional-td3-sac"
    """the Weights & Biases project of --track"""
    wandb_entity: Optional[str] = None
    """the Weights & Biases entity (user or team) of --track (default: yours)"""


def check_run_args(args: RunArgs):
    """RunArgs' flags: a mistake is a UserError, raised before the run folder exists."""
    checks.at_least_one(args, "total_timesteps", "eval_freq", "eval_episodes", "log_freq", "checkpoint_freq", "video_freq")
    checks.not_negative(args, "threads", "calibration_episodes", "calibration_freq")
    checks.finite_not_negative(args, *NOISE_FLAGS)
    if args.sticky_actions >= 1:
        raise UserError(f"--sticky-actions is a probability in [0, 1), got {args.sticky_actions}")
    problem = check_risk(args.risk, args.risk_param)
    if problem:
        raise UserError(problem)
    if args.track:  # before the run folder exists: a missing optional dependency leaves nothing behind
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise UserError("--track needs wandb, an optional dependency: pip install -r requirements-track.txt") from None
    if args.resume and not args.run_name:
        raise UserError("--resume needs --run-name: the folder to continue")


def open_run_dir(args: RunArgs, algo: str, risk_param: Optional[float]) -> str:
    """The run folder (created, and checked writable): --run-name, else utils.naming.run_name."""
    name = args.run_name or run_name({**asdict(args), "risk_param": risk_param}, algo, int(time.time()))
    run_dir = os.path.join(args.output_dir, name)
    try:
        os.makedirs(run_dir, exist_ok=True)
        probe = os.path.join(run_dir, ".write_test")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as e:
        raise UserError(f"cannot write the output folder {run_dir!r}: {e.strerror}") from None
    return run_dir


def after_event_files(run_dir: str) -> None:
    """Wait (a second at most) until the clock has left the second every TensorBoard event file in
    run_dir is named at, so that a resumed run's file is read after them. TensorBoard reads a folder's
    files in name order, events.out.tfevents.<second>.<host>.<pid>.<n>: named in the same second and
    the same process, the resumed run's "...10" sorts before the stopped run's "...9", its purge_step
    hides nothing, and the stopped run's events come last (a resume test did this on a fast machine)."""
    named = [name.split(".")[3] for name in os.listdir(run_dir) if name.startswith("events.out.tfevents.")]
    latest = max((int(second) for second in named if second.isdigit()), default=None)
    wait = latest + 1 - time.time() if latest is not None else 0
    if 0 < wait <= 1:  # not for a file dated ahead by a skewed clock
        time.sleep(wait)


class NonFiniteFlag:
    """The first step whose losses were not all finite, kept on the training device: recording costs
    no host-device synchronisation; `check` reads it (at logging, evaluation and checkpoint steps)."""

    def __init__(self, device):
        self.step = torch.zeros((), dtype=torch.int64, device=device)  # 0: none so far

    def record(self, step: int, *losses):
        finite = torch.stack([loss.float() for loss in losses]).isfinite().all()
        self.step = torch.where(finite | (self.step > 0), self.step, step)

    def check(self):
        """Stop the run (FloatingPointError, exit status 1) if a loss was ever non-finite."""
        step = int(self.step)
        if step:
            raise FloatingPointError(f"non-finite loss at step {step}")


def refuse_changed_method(args, config_path: str):
    """--resume of a run made with other values of the script's own flags (its method: Args beyond
    RunArgs) is refused: a default that changed (FQF's --target-atom-weights) must not switch a run's
    method halfway. Keys the old config.json lacks (flags added since) are not compared."""
    if not os.path.exists(config_path):
        return
    with open(config_path) as f:
        made = json.load(f)
    now = json.loads(json.dumps(asdict(args)))  # as config.json holds them (tuples as lists)
    own = set(now) - {f.name for f in fields(RunArgs)}
    changed = sorted(k for k in own if k in made and made[k] != now[k])
    if changed:
        given = " ".join(f"--{k.replace('_', '-')} {made[k]}" for k in changed)
        raise UserError(f"--resume: the run in {os.path.dirname(config_path)} was made with {given} "
                        f"(its config.json); give the same to continue it")


class Run:
    """One run's folder, environments and outputs (see the module's docstring for the order of calls).

    Attributes a script reads: args, algo, dir, env, eval_env, device, noise (the stochastic-task
    flags), risk_param (eta of --risk, None when neutral), writer (TensorBoard), nonfinite, start_step,
    summary (set when --resume finds the run finished: train returns it at once). A script sets
    `model`: the fields of model.pt besides the ones every script has (nn.Modules are saved as
    their CPU state_dicts).
    """

    def __init__(self, args: RunArgs, script_file: str):
        self.args, self.algo = args, Path(script_file).stem
        check_run_args(args)
        self.noise = {name: getattr(args, name) for name in NOISE_FLAGS}
        self.risk_param = risk_parameter(args.risk, args.risk_param)
        # first: a Bullet env prints a banner on stderr, before any later error
        self.dir = open_run_dir(args, self.algo, self.risk_param)
        try:
            self.env = make_env(args.env, **self.noise)
            # --capture-video: the evaluation environment also renders frames; its episodes are the same
            self.eval_env = make_env(args.env, render_mode="rgb_array" if args.capture_video else None, **self.noise)
            if args.capture_video:
                check_renders(self.eval_env, args.env)
        except UserError:
            with contextlib.suppress(OSError):  # the fresh folder is empty: a rejected run leaves none
                os.rmdir(self.dir)
            raise
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)
        if args.threads:
            torch.set_num_threads(args.threads)
        self.device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
        self.nonfinite = NonFiniteFlag(self.device)
        self.summary_path = os.path.join(self.dir, "summary.json")
        self.checkpoint_path = os.path.join(self.dir, "checkpoint.pt")
        self.summary, self.model, self.start_step, self.elapsed = None, {}, 0, 0.0
        self.closing, self.tracker, self.tracked_videos, self.writer = [], None, set(), None
        if args.resume and os.path.exists(self.summary_path):
            with open(self.summary_path) as f:
                summary = json.load(f)
            if args.total_timesteps == summary["steps"]:  # finished already: nothing to do, train returns it
                self.summary = summary
            if args.total_timesteps != summary["steps"] and not self.continues(summary["steps"]):
                self.summary = summary  # a refusal: the folder is left as it was
            if self.summary is not None:
                self.env.close()
                self.eval_env.close()

    def continues(self, steps: int) -> bool:
        """--resume of a run that finished at `steps`, with another --total-timesteps: a larger one continues
        it from its last checkpoint (its summary.json goes: the run is unfinished until it ends again);
        anything else is refused, before the folder changes."""
        total = self.args.total_timesteps
        problem = None
        if total < steps:
            problem = f"the run in {self.dir!r} has {steps} steps already: --total-timesteps {total} would be fewer"
        elif not os.path.exists(self.checkpoint_path):
            problem = (f"the run in {self.dir!r} finished at {steps} steps without its checkpoint.pt (removed: "
                       f"--no-keep-checkpoint, or made before runs kept it), so it cannot be continued")
        if problem:
            self.env.close()
            self.eval_env.close()
            raise UserError(problem)
        os.remove(self.summary_path)
        return True

    def resume(self, modules: dict, **tensors) -> int:
        """With --resume and a checkpoint.pt: its state into `modules` (name -> anything with
        state_dict / load_state_dict) and `tensors` (name -> a tensor, copied in place), and the
        random states. Then the outputs are opened (config.json, W&B, TensorBoard, eval.csv).
        Returns the step to continue after (0 for a new run)."""
        args, device = self.args, self.device
        self.modules, self.tensors = modules, tensors
        if args.resume and os.path.exists(self.checkpoint_path):
            refuse_changed_method(args, os.path.join(self.dir, "config.json"))
            ckpt = load_checkpoint(self.checkpoint_path)
            for key, m in modules.items():
                capturable = [g.get("capturable") for g in getattr(m, "param_groups", [])]  # this run's
                m.load_state_dict(ckpt[key])
                if capturable:  # an optimiser: as this run built it, whichever device saved it
                    set_capturable(m, bool(capturable[0]))
            with torch.no_grad():
                for key, t in tensors.items():
                    t.copy_(ckpt[key])
            self.start_step, self.elapsed = ckpt["step"], ckpt["elapsed"]
            set_rng_state(ckpt["rng"], device)
        with open(os.path.join(self.dir, "config.json"), "w") as f:
            json.dump({**asdict(args), "risk_param": self.risk_param, "algo": self.algo, "device": str(device)}, f, indent=2)
        self.tracker = start_tracking(args, self.algo, self.dir) if args.track else None
        # purge_step hides TensorBoard events a killed run wrote after its checkpoint
        if self.start_step:
            after_event_files(self.dir)
        self.step = self.start_step  # the last step done
        self.writer = SummaryWriter(self.dir, purge_step=self.start_step + 1 if self.start_step else None)
        self.eval_file, self.eval_csv, kept_rows = open_resumed_csv(
            os.path.join(self.dir, "eval.csv"), ["step", "mean_return", "std_return", "wall_time"], self.start_step)
        self.last_eval = (float(kept_rows[-1][1]), float(kept_rows[-1][2])) if kept_rows else (float("nan"), float("nan"))
        return self.start_step

    def on_close(self, close):
        """Call close() when the run's outputs are closed (utils.calibration's environment and CSV)."""
        self.closing.append(close)

    def start(self):
        """The environments' first reset (a resumed run starts a new episode: the simulator's state is
        not in the checkpoint), the clock and the progress bar -> the first observation."""
        args = self.args
        self.eval_env.reset(seed=args.seed + 10_000 + self.start_step)
        if args.capture_video:  # wrapped after the seeded reset: its episode k is the (k mod eval_episodes)-th of an evaluation
            every = args.eval_episodes * args.video_freq
            self.eval_env = EpisodeVideos(self.eval_env, os.path.join(self.dir, "videos"),
                                          trigger=lambda episode: episode % every == 0, name_prefix="eval")
        obs, _ = self.env.reset(seed=args.seed + self.start_step)
        self.started = time.time() - self.elapsed
        self.bar = tqdm(total=args.total_timesteps, initial=self.start_step, unit="step", dynamic_ncols=True,
                        disable=not (args.progress and sys.stderr.isatty()))
        return obs

    def log_episode(self, step: int, info: dict):
        """The return and length of a training episode that ended at `step`."""
        self.writer.add_scalar("charts/episodic_return", info["episode"]["r"], step)
        self.writer.add_scalar("charts/episodic_length", info["episode"]["l"], step)

    def evaluation_due(self, step: int) -> bool:
        return step % self.args.eval_freq == 0 or step == self.args.total_timesteps

    def evaluate(self, step: int, actor):
        """--eval-episodes deterministic episodes of actor.act: a row of eval.csv, TensorBoard, model.pt."""
        args = self.args
        self.nonfinite.check()  # a non-finite update must not reach model.pt or the checkpoint
        if args.capture_video:
            self.eval_env.name_prefix = f"eval-step{step}"  # the file is named when its episode starts
        self.last_eval = evaluate(actor, self.eval_env, args.eval_episodes, self.device)
        self.eval_csv.writerow([step, f"{self.last_eval[0]:.4f}", f"{self.last_eval[1]:.4f}", f"{time.time() - self.started:.2f}"])
        self.eval_file.flush()
        self.writer.add_scalar("eval/mean_return", self.last_eval[0], step)
        self.writer.add_scalar("eval/std_return", self.last_eval[1], step)
        self.save_model(os.path.join(self.dir, "model.pt"))
        if self.tracker is not None and args.capture_video:
            track_new_videos(self.tracker, os.path.join(self.dir, "videos"), self.tracked_videos)
        self.bar.set_postfix(eval=f"{self.last_eval[0]:.1f}")

    def save_model(self, path: str):
        """model.pt: what algos/evaluate.py rebuilds the actor and critic from, on any device."""
        space = self.env.action_space
        save_atomic({
            "algo": self.algo, "env": self.args.env, "obs_dim": self.env.observation_space.shape[0],
            "act_dim": space.shape[0], "action_low": space.low.tolist(), "action_high": space.high.tolist(),
            "gamma": self.args.gamma, **{key: saved(value) for key, value in self.model.items()},
        }, path)

    def save_checkpoint(self, step: int):
        """checkpoint.pt: every module of resume(), its tensors, the step, the clock, the random states."""
        state = {key: m.state_dict() for key, m in self.modules.items()}
        save_atomic({**state, **{key: t.detach() for key, t in self.tensors.items()}, "step": step,
                     "elapsed": time.time() - self.started, "rng": rng_state(self.device)}, self.checkpoint_path)

    def end_step(self, step: int):
        """steps/s every --log-freq steps, checkpoint.pt every --checkpoint-freq, the progress bar."""
        args = self.args
        if step % args.log_freq == 0:
            self.writer.add_scalar("charts/SPS", step / (time.time() - self.started), step)
        if step % args.checkpoint_freq == 0 and step < args.total_timesteps:
            self.nonfinite.check()  # a non-finite update must not reach model.pt or the checkpoint
            self.save_checkpoint(step)
        self.step = step
        self.bar.update(1)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, traceback):
        self.bar.close()
        self.writer.close()
        self.eval_file.close()
        self.env.close()
        self.eval_env.close()
        for close in self.closing:
            close()
        if self.tracker is not None:
            if self.args.capture_video:
                track_new_videos(self.tracker, os.path.join(self.dir, "videos"), self.tracked_videos)
            self.tracker.finish()
        if isinstance(exc, NonFiniteAction):
            self.nonfinite.check()  # an update that was not finite made the action so: name that step
            raise FloatingPointError(f"non-finite action at step {self.step + 1}") from None
        return False

    def finish(self) -> dict:
        """summary.json (the final evaluation, where the outputs are); checkpoint.pt of the last step, which
        --resume with a larger --total-timesteps continues from (--no-keep-checkpoint: removed)."""
        args = self.args
        summary = {"final_mean_return": self.last_eval[0], "final_std_return": self.last_eval[1], "run_dir": self.dir,
                   "steps": args.total_timesteps, "wall_time": time.time() - self.started, "algo": self.algo,
                   "env": args.env, "n_quantiles": getattr(args, "n_quantiles", None), "seed": args.seed}
        if args.keep_checkpoint:  # as a longer run's checkpoint at this step: the random states of its end
            self.save_checkpoint(args.total_timesteps)
        elif os.path.exists(self.checkpoint_path):
            os.remove(self.checkpoint_path)  # model.pt and the logs are what stays (a full buffer is GBs)
        with open(self.summary_path, "w") as f:
            json.dump(summary, f, indent=2)
        return summary


def main(train, Args):
    """A script's command line: its Args from the flags, train(args), and the exit status:
    0 done, 2 a user's mistake (one `error:` line), 1 a non-finite loss, 130 interrupted (Ctrl-C);
    the outputs written so far are kept in every case. Args.REFUSED (flag -> why), where a script
    has it: the sibling scripts' flags it refuses with one line (an expected-value agent's quantiles)."""
    for arg in sys.argv[1:]:
        flag = arg.split("=", 1)[0]
        if flag in getattr(Args, "REFUSED", {}):
            print(f"error: {flag} does not apply to {Path(sys.argv[0]).stem}: {Args.REFUSED[flag]}", file=sys.stderr)
            sys.exit(2)
    args = tyro.cli(Args)
    try:
        result = train(args)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except FloatingPointError as e:
        print(f"error: {e}; the outputs written so far are kept", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted: the outputs written so far are kept; --resume continues from the last checkpoint",
              file=sys.stderr)
        sys.exit(130)
    print(f"final evaluation: {result['final_mean_return']:.2f} +- {result['final_std_return']:.2f}; "
          f"outputs in {result['run_dir']}")
