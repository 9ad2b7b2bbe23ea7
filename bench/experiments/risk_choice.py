"""Which way the agents trained on tasks.risky:RiskyChoice-v0 take, per --risk setting and algorithm.

    python bench/experiments/risk_choice.py runs/risky [--out FIGDIR] [--algos "sac_qr sac_iqn sac_fqf"]

Reads every finished run folder under DIR (at any depth: one sweep folder per setting, as the README's
commands make them) whose environment is RiskyChoice-v0, rebuilds its final actor from model.pt
(algos/evaluate.py's loader: the Actor of the script that trained it), and reads the share of the
risky way it takes, x = (a + 1) / 2 of its deterministic action (the task's observation is constant,
so one action is the whole policy). From x the task's closed forms (algos/tasks/risky.py) give the
policy's return distribution: mean 1 + 0.5 x, mean of its lower 10 % tail 1 - 4 x. Beside x, what
the final critic says (its distorted value Q_beta of x = 0 and of x = 1, the one the actor's objective
follows) and the actor's output before its tanh: an actor on one side whose critic ranks the other
first is stuck, not misinformed.

Writes into FIGDIR (default DIR/plots/): risk_choice.csv (one row per run), risk_choice.md (per
setting and algorithm: x of each seed, how many seeds chose the risky way, x > 1/2, and the
closed-form mean and lower tail of the mean x, how many critics rank the risky way first, the
pre-tanh outputs), and risk_choice.png (x per setting and algorithm,
one dot per seed, the bar their mean).
"""

import argparse
import csv
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, str(ROOT))
from bench.errors import UserError, exit_with  # noqa: E402
from bench.paths import load_algo  # noqa: E402

TASK = "RiskyChoice-v0"


def load_evaluate():
    """algos/evaluate.py, whose load_model and load_script this uses; loading it puts the algos folder
    on sys.path (the scripts, and critic_risk_values, import utils.* from it)."""
    return load_algo("evaluate")


def setting_name(config: dict) -> str:
    """'neutral', or the distortion and its eta: 'cvar 0.25'."""
    risk = config.get("risk", "neutral")
    return risk if risk == "neutral" else f"{risk} {config['risk_param']:g}"


def risky_share(script, model: dict) -> float:
    """x of the model's final deterministic action at the task's constant observation [1.0]."""
    import torch

    actor = script.Actor(model["obs_dim"], model["act_dim"], model["hidden_dim"])
    actor.load_state_dict(model["actor"])
    with torch.no_grad():
        action = actor.act(torch.ones(1, model["obs_dim"])).item()
    return (min(max(action, -1.0), 1.0) + 1.0) / 2.0


def pre_tanh(x: float) -> float:
    """u with tanh(u) = 2x - 1, the actor's output before its tanh: at |u| = 4, tanh' = 1 - tanh^2 is
    1.3e-3, so the actor's gradient through it is about a thousandth of the critic's dQ/da."""
    return math.atanh(min(max(2.0 * x - 1.0, -1.0 + 1e-7), 1.0 - 1e-7))


def critic_risk_values(script, model: dict, config: dict) -> tuple:
    """(Q_beta(safe), Q_beta(risky)): the final critic's distorted value of x = 0 and x = 1, the value the
    actor's objective follows (TD3: critic 1; SAC: the lower of the critics), read with each script's
    own functions (QR: its staircase weights; IQN: its quantiles at beta of a 1000-point grid; FQF: at
    the fractions its FPN proposes). Where the actor sits on one side and its critic ranks the other
    first, the critic knew and the actor did not move."""
    import torch
    from utils.risk import distortion, staircase_weights  # the scripts' own (algos/utils/risk.py)

    risk, eta = config.get("risk", "neutral"), config.get("risk_param")
    obs, actions = torch.ones(2, model["obs_dim"]), torch.tensor([[-1.0], [1.0]])  # x = 0, x = 1
    base, _, strategy = model["algo"].partition("_")
    with torch.no_grad():
        if strategy == "qr":
            critic = script.QuantileCritics(model["obs_dim"], model["act_dim"], model["hidden_dim"],
                                            model["n_quantiles"], model["n_critics"])
            critic.load_state_dict(model["critic"])
            edges = torch.linspace(0, 1, model["n_quantiles"] + 1)
            weights = None if risk == "neutral" else staircase_weights(edges, risk, eta)
            q = script.risk_q_value(critic(obs, actions), weights)  # (C, 2)
        else:
            critic = script.ImplicitQuantileCritics(model["obs_dim"], model["act_dim"], model["hidden_dim"],
                                                    model["embedding_dim"], model["n_cosines"], model["n_critics"])
            critic.load_state_dict(model["critic"])
            if strategy == "iqn":
                grid = (torch.arange(1000) + 0.5) / 1000
                q = critic(obs, actions, distortion(grid, risk, eta)).mean(-1)  # (C, 2)
            else:
                fpn = script.FractionProposals(model["embedding_dim"], model["n_quantiles"], model["n_critics"])
                fpn.load_state_dict(model["fpn"])
                features = critic.state_action_features(obs, actions)
                taus, _ = fpn(features)
                q = script.risk_q_value(taus, critic(features, script.midpoint_fractions(taus)), risk, eta)
    q = q[0] if base == "td3" else q.min(dim=0).values
    return float(q[0]), float(q[1])


def collect(root: Path, algos=None) -> list:
    evaluate = load_evaluate()
    rows = []
    for config_path in sorted(root.rglob("config.json")):
        run_dir = config_path.parent
        with open(config_path) as f:
            config = json.load(f)
        if not config.get("env", "").endswith(TASK) or not (run_dir / "summary.json").exists():
            continue
        if algos and config["algo"] not in algos:
            continue
        model = evaluate.load_model(run_dir / "model.pt")
        script = evaluate.load_script(model["algo"])  # the Actor and critic of the script that trained it
        x = risky_share(script, model)
        q_safe, q_risky = critic_risk_values(script, model, config)
        rows.append({"setting": setting_name(config), "algo": config["algo"], "seed": int(config["seed"]),
                     "n_quantiles": int(config["n_quantiles"]), "risky_share": round(x, 4),
                     "mean_return": round(1 + 0.5 * x, 4), "lower_tail_10": round(1 - 4 * x, 4),
                     "pre_tanh": round(pre_tanh(x), 3), "critic_q_safe": round(q_safe, 4),
                     "critic_q_risky": round(q_risky, 4), "run": str(run_dir.relative_to(root))})
    return rows


SETTING_ORDER = ["neutral", "cvar", "wang -", "power -", "cpw", "wang", "power"]


def setting_key(name: str):
    for i, prefix in enumerate(SETTING_ORDER):
        if name.startswith(prefix):
            return i, name
    return len(SETTING_ORDER), name


def algo_key(algo: str):
    base, _, strategy = algo.partition("_")
    return ["sac", "td3"].index(base) if base in ("sac", "td3") else 2, ["qr", "iqn", "fqf"].index(strategy) if strategy in ("qr", "iqn", "fqf") else 3


def markdown(groups: dict) -> str:
    lines = ["# Which way the agents take on RiskyChoice-v0", "",
             "x: the share of the risky way of the final deterministic action (0 safe, 1 risky); risky: seeds with x > 1/2.",
             "Mean and lower 10 % tail: of the return distribution of the mean x, in closed form (1 + 0.5 x and 1 - 4 x).",
             "Critic ranks risky first: seeds whose final critic gives x = 1 a higher distorted value Q_beta than x = 0",
             "(the value the actor's objective follows); pre-tanh: the actor's output before its tanh, per seed.", "",
             "| setting | algorithm | x per seed | risky | mean x | mean return | lower 10 % tail | critic ranks risky first | pre-tanh per seed |",
             "|---|---|---|---:|---:|---:|---:|---:|---|"]
    for (setting, algo), runs in groups.items():
        xs = [r["risky_share"] for r in runs]
        mean = sum(xs) / len(xs)
        pre = [r["pre_tanh"] for r in runs]
        lines.append(f"| {setting} | {algo} | {' / '.join(f'{x:.2f}' for x in xs)} | {sum(x > 0.5 for x in xs)} of {len(xs)} | "
                     f"{mean:.2f} | {1 + 0.5 * mean:.2f} | {1 - 4 * mean:.2f} | "
                     f"{sum(r['critic_q_risky'] > r['critic_q_safe'] for r in runs)} of {len(xs)} | "
                     f"{' / '.join(f'{u:.1f}' for u in pre)} |")
    return "\n".join(lines) + "\n"


def figure(groups: dict, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings = sorted({s for s, _ in groups}, key=setting_key)
    algos = sorted({a for _, a in groups}, key=algo_key)
    width = 0.8 / len(algos)
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(settings), 3.6))
    for j, algo in enumerate(algos):
        for i, setting in enumerate(settings):
            runs = groups.get((setting, algo))
            if not runs:
                continue
            xs = [r["risky_share"] for r in runs]
            center = i - 0.4 + width * (j + 0.5)
            ax.bar(center, sum(xs) / len(xs), width * 0.9, color=f"C{j}", alpha=0.5, label=algo if i == 0 else None)
            ax.plot([center] * len(xs), xs, "o", color=f"C{j}", markersize=4)
    ax.axhline(0.5, color="gray", linewidth=0.8, linestyle="--")
    ax.set_xticks(range(len(settings)), settings)
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("x: share of the risky way")
    seeds = sorted({len(runs) for runs in groups.values()})
    ax.set_title(f"RiskyChoice-v0: the way each agent takes ({'/'.join(map(str, seeds))} seeds; dots: seeds)", fontsize=9)
    ax.legend(fontsize=8, loc="center right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="risk_choice.py", description=__doc__.split("\n")[0])
    p.add_argument("root", metavar="DIR", help="folder of the RiskyChoice-v0 runs (searched at any depth)")
    p.add_argument("--out", help="folder of the outputs (default: DIR/plots)")
    p.add_argument("--algos", help="only these algorithms (space-separated; default: all found)")
    args = p.parse_args(argv)
    root = Path(args.root)
    if not root.is_dir():
        raise UserError(f"{root} is not a folder")
    rows = collect(root, args.algos.split() if args.algos else None)
    if not rows:
        raise UserError(f"{root} holds no finished {TASK} run")
    out = Path(args.out) if args.out else root / "plots"
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "risk_choice.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    groups = defaultdict(list)
    for row in sorted(rows, key=lambda r: (setting_key(r["setting"]), algo_key(r["algo"]), r["seed"])):
        groups[row["setting"], row["algo"]].append(row)
    (out / "risk_choice.md").write_text(markdown(groups))
    figure(groups, out / "risk_choice.png")
    print(f"{len(rows)} runs in {len(groups)} groups (setting, algorithm): risk_choice.md/.csv/.png in {out}")
    return 0


if __name__ == "__main__":
    exit_with(main)
