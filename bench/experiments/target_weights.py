"""Why FQF's target atoms are weighted by their widths: the bias of equal weights, computed exactly.

    python bench/experiments/target_weights.py [--gammas 0.9 0.99] [--out docs/figures/target_weights.md]
    python bench/experiments/target_weights.py --n-quantiles 7 51 [--gammas 0.99]

A task whose return distribution is known: one state, one action, a skewed reward every step (R
exponential with mean 1, as its 1000 equiprobable quantiles: -ln(1 - u) at u = (m + 1/2) / 1000),
discount gamma, no end. Its return Z = sum_t gamma^t R_t, the R_t independent, has the mean E[Z] =
E[R] / (1 - gamma) exactly (E[R] the mean of the 1000 atoms). A critic of N quantiles at fixed
unequal fractions 0 = tau_0 < ... < tau_N = 1 (FQF's, frozen) is trained by the quantile-regression backup until it stops moving: each
backup sets q_i to the tau_hat_i quantile (tau_hat_i = (tau_i + tau_{i+1}) / 2) of the target
distribution, the atoms r + gamma q_j with probabilities P(r) w_j, which is what the quantile loss
converges to for that target (its minimiser; kappa -> 0). Two weightings of the target atoms:

    equal:  w_j = 1 / N                      (FQF's paper, and the paper's)
    width:  w_j = tau_{j+1} - tau_j          (the critic's own staircase: `--target-atom-weights width`)

The critic's value is FQF's Q = sum_j (tau_{j+1} - tau_j) q_j. The target's mean is E[R] + gamma
sum_j w_j q_j, so under equal weights each backup adds

    gamma * b,   b = sum_j (1/N - (tau_{j+1} - tau_j)) q_j

to the mean a width-weighted target would have: b > 0 where the fractions crowd at the top (the
narrow steps hold the large q_j, and equal weights give them more than their width), b < 0 where
they crowd at the bottom. The bootstrap carries it: a fixed point Q = E[R] + gamma (Q + b) is off by
gamma b / (1 - gamma), 9 b at gamma 0.9, 99 b at 0.99. What is left under width is the quantile
projection's own error (N atoms for a continuous return), the same as QR-DQN's at those fractions.

More atoms do not shrink b where the fractions keep their shape: with tau_j = F(j / N) for a smooth
F, b -> integral_0^1 (1 - F'(u)) q(F(u)) du as N grows (q the quantile function), the mean of the
distorted return q(F(U)) less the true one, not 0. --n-quantiles shows it: at each N, fractions of
one shape, crowded at the top (tau = 1 - (1 - u)^3, near the N = 7 "top" below), at the bottom
(tau = u^3) and equal.

Prints (and writes with --out) one row per gamma, fractions and weighting: the fixed point's Q, the
true mean, Q's bias, b at the fixed point, gamma b / (1 - gamma), and the backups it took. Seconds
on a CPU (--n-quantiles 7 51 200: minutes, N = 200 the slow one); tests/test_target_weights.py
checks the backup by hand and the signs and scales.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

REWARD_ATOMS = 1000
REWARDS = -np.log(1 - (np.arange(REWARD_ATOMS) + 0.5) / REWARD_ATOMS)  # exponential(1): skewed to the right
REWARD_PROBS = np.full(REWARD_ATOMS, 1.0 / REWARD_ATOMS)
# N = 7 fractions, unequal: crowded at the top (as FQF's proposals go where the quantile function is
# steep, the rare large returns), its mirror crowded at the bottom, and equal fractions (the control)
FRACTIONS = {
    "top": np.array([0.0, 0.4, 0.65, 0.8, 0.9, 0.95, 0.98, 1.0]),
    "bottom": np.array([0.0, 0.02, 0.05, 0.1, 0.2, 0.35, 0.6, 1.0]),
    "equal": np.linspace(0.0, 1.0, 8),
}
WEIGHTINGS = ("equal", "width")
# the same crowding at any N: tau_j = F(j / N)
SHAPES = {
    "top": lambda u: 1 - (1 - u) ** 3,
    "bottom": lambda u: u ** 3,
    "equal": lambda u: u,
}


def shaped_fractions(n: int) -> dict:
    """{shape: taus (n + 1,)}, tau_j = F(j / n) for each F of SHAPES."""
    u = np.linspace(0.0, 1.0, n + 1)
    return {name: f(u) for name, f in SHAPES.items()}


def atom_weights(taus: np.ndarray, weighting: str) -> np.ndarray:
    """w (N,) of the target atoms: 1/N each (equal) or the steps' widths tau_{j+1} - tau_j (width)."""
    n = len(taus) - 1
    return np.full(n, 1.0 / n) if weighting == "equal" else np.diff(taus)


def backup(q: np.ndarray, taus: np.ndarray, weights: np.ndarray, gamma: float,
           rewards=REWARDS, reward_probs=REWARD_PROBS) -> np.ndarray:
    """One quantile-regression backup at fixed fractions: q' (N,), q'_i the tau_hat_i quantile of the
    target distribution {r_m + gamma q_j with probability P(r_m) w_j}.

        q'_i = min { x : P(target <= x) >= tau_hat_i },  tau_hat_i = (tau_i + tau_{i+1}) / 2

    (the minimiser of sum_i E[rho_tau_hat_i(target - q'_i)], the quantile loss with kappa -> 0).
    """
    atoms = (rewards[:, None] + gamma * q[None, :]).ravel()  # (M * N,)
    probs = (reward_probs[:, None] * weights[None, :]).ravel()
    order = np.argsort(atoms, kind="stable")
    cdf = np.cumsum(probs[order])
    tau_hats = (taus[:-1] + taus[1:]) / 2
    return atoms[order][np.minimum(np.searchsorted(cdf, tau_hats - 1e-12), len(atoms) - 1)]


def staircase_mean(q: np.ndarray, taus: np.ndarray) -> float:
    """FQF's Q = sum_i (tau_{i+1} - tau_i) q_i."""
    return float(np.diff(taus) @ q)


def per_backup_bias(q: np.ndarray, taus: np.ndarray) -> float:
    """b = sum_j (1/N - (tau_{j+1} - tau_j)) q_j: what equal weights add to the target's mean, over gamma."""
    return float((atom_weights(taus, "equal") - atom_weights(taus, "width")) @ q)


def fixed_point(taus: np.ndarray, weighting: str, gamma: float, tol=1e-10, max_backups=100_000):
    """q (N,) where the backup stops moving (max change below tol), and the backups it took."""
    weights = atom_weights(taus, weighting)
    q = np.zeros(len(taus) - 1)
    for k in range(1, max_backups + 1):
        new = backup(q, taus, weights, gamma)
        if np.abs(new - q).max() < tol:
            return new, k
        q = new
    raise RuntimeError(f"no fixed point in {max_backups} backups")


def table(gammas, fractions=None) -> list:
    """One dict per gamma and fractions ({name: taus}, default FRACTIONS): each weighting's fixed point (q, Q, its bias against the true
    mean, backups), b at equal's fixed point and what the bootstrap makes of it, gamma b / (1 - gamma),
    beside the difference it predicts, Q(equal) - Q(width)."""
    rows = []
    for gamma in gammas:
        true_mean = float(REWARDS @ REWARD_PROBS) / (1 - gamma)
        for name, taus in (FRACTIONS if fractions is None else fractions).items():
            row = dict(gamma=gamma, fractions=name, n=len(taus) - 1, true_mean=true_mean)
            for weighting in WEIGHTINGS:
                q, backups = fixed_point(taus, weighting, gamma)
                row[weighting] = dict(q=q, Q=staircase_mean(q, taus), backups=backups)
                row[weighting]["bias"] = row[weighting]["Q"] - true_mean
            row["b"] = per_backup_bias(row["equal"]["q"], taus)
            row["carried"] = gamma * row["b"] / (1 - gamma)
            row["difference"] = row["equal"]["Q"] - row["width"]["Q"]
            rows.append(row)
    return rows


def markdown(rows, with_n=False) -> str:
    lines = ["| gamma | " + ("N | fractions" if with_n else "fractions (N = 7)") + " | true mean | Q, width | its bias | Q, equal | its bias | "
             "b = sum_j (1/N - w_j) q_j | gamma b / (1 - gamma) | Q(equal) - Q(width) |",
             "|---|" + ("---:|" if with_n else "") + "---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        w, e = r["width"], r["equal"]
        lines.append(f"| {r['gamma']} | " + (f"{r['n']} | " if with_n else "") + f"{r['fractions']} | {r['true_mean']:.2f} | {w['Q']:.2f} | {w['bias']:+.2f} | "
                     f"{e['Q']:.2f} | {e['bias']:+.2f} | {r['b']:+.3f} | {r['carried']:+.2f} | {r['difference']:+.2f} |")
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--gammas", type=float, nargs="+", default=[0.9, 0.99])
    parser.add_argument("--n-quantiles", type=int, nargs="+",
                        help="fractions of one shape at each N (SHAPES), in place of the N = 7 ones of FRACTIONS")
    parser.add_argument("--out", type=Path, help="also write the table here (Markdown)")
    args = parser.parse_args()
    if any(not 0 < g < 1 for g in args.gammas):
        sys.exit("error: --gammas: each in (0, 1), the return of a task with no end diverges at 1")
    if args.n_quantiles and min(args.n_quantiles) < 2:
        sys.exit("error: --n-quantiles: each at least 2 (one quantile has no unequal fractions)")
    if args.n_quantiles:
        rows = [r for n in args.n_quantiles for r in table(args.gammas, shaped_fractions(n))]
        text = markdown(sorted(rows, key=lambda r: (r["gamma"], list(SHAPES).index(r["fractions"]), r["n"])), with_n=True)
    else:
        text = markdown(table(args.gammas))
    print(text, end="")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
