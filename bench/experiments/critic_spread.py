"""Does the implicit critic at fixed fractions fit the quantiles' spread as sac_qr's critic does? (issue 30)

    python bench/experiments/critic_spread.py [--steps 3000] [--n-quantiles 7] [--merge-hidden-dims "64"] [--seed 0]

At sac_qr's fractions tau_i = (2i + 1) / (2N) our IQN critic is sac_qr's output layer factored,
Z_i(s, a) = sum_e w_e phi_e(tau_i) psi_e(s, a) + b (one bias for all N quantiles) against sac_qr's
Z_i = sum_e W_ie psi_e(s, a) + b_i. A spread of the quantiles that does not depend on (s, a) sits in
sac_qr's N biases; the implicit critic must build it from nearly constant features. The check,
outside RL: each critic (the scripts' own classes, default sizes, twin) fits a known distribution

    Z*(s, a) = Q*(s, a) + sigma * eps,  eps ~ N(0, 1),  Q* a random tanh MLP scaled to mean 100, std 50

(Hopper-like magnitudes; sigma = 5, a spread the same everywhere) with the quantile Huber loss at
the N fixed fractions, Adam at 3e-4, fresh Gaussian (s, a) and M = 25 target atoms each step, the
same data for every critic. Reported at several steps, on a fixed test set: the error of the mean
(MSE over Var(Q*)), the error of the spread (the RMS over the test set and the N fractions of
(Z_i - mean_j Z_j) - sigma * (Phi^-1(tau_i) - mean_j Phi^-1(tau_j)), over sigma) and the loss.
Prints a Markdown table.
"""

import argparse
import os
import sys
import time

import torch
import torch.nn as nn

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "algos"))

OBS, ACT, BATCH, ATOMS, SIGMA, LR = 15, 3, 256, 25, 5.0, 3e-4
MARKS = (500, 1000, 2000, 3000, 5000, 8000)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--n-quantiles", type=int, default=7)
    p.add_argument("--merge-hidden-dims", default="64", help="the IQN critics with a layer after the merge")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    import sac_iqn
    import sac_qr

    torch.manual_seed(args.seed)
    teacher = nn.Sequential(nn.Linear(OBS + ACT, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1))
    with torch.no_grad():
        scale = teacher(torch.randn(4096, OBS + ACT))[:, 0]
        mu, sd = scale.mean(), scale.std()

    def q_star(x):
        with torch.no_grad():
            return 100 + 50 * (teacher(x)[:, 0] - mu) / sd

    n = args.n_quantiles
    taus = sac_qr.fixed_fractions(n)
    offsets = torch.distributions.Normal(0.0, 1.0).icdf(taus.double()).float()
    offsets = SIGMA * (offsets - offsets.mean())  # the true Z_i - mean_j Z_j, the same for every (s, a)
    test = torch.randn(2048, OBS + ACT, generator=torch.Generator().manual_seed(args.seed + 1))
    q_test = q_star(test)

    critics = {"sac_qr": lambda: sac_qr.QuantileCritics(OBS, ACT, 256, n, 2),
               "sac_iqn --fraction-sampling fixed": lambda: sac_iqn.ImplicitQuantileCritics(OBS, ACT, 256, 256, 64, 2)}
    for h in [int(h) for h in args.merge_hidden_dims.split()]:
        critics[f"... --merge-hidden-dim {h}"] = lambda h=h: sac_iqn.ImplicitQuantileCritics(OBS, ACT, 256, 256, 64, 2,
                                                                                            merge_hidden_dim=h)
    marks = [m for m in MARKS if m <= args.steps]
    rows = []
    for name, make in critics.items():
        torch.manual_seed(args.seed + 2)
        critic = make()
        predict = (lambda o, a: critic(o, a)) if name == "sac_qr" else (lambda o, a: critic(o, a, taus))
        opt = torch.optim.Adam(critic.parameters(), lr=LR)
        data = torch.Generator().manual_seed(args.seed + 3)
        cells, start, losses = [], time.time(), []
        for step in range(1, args.steps + 1):
            x = torch.randn(BATCH, OBS + ACT, generator=data)
            target = q_star(x).unsqueeze(-1) + SIGMA * torch.randn(BATCH, ATOMS, generator=data)
            quantiles = predict(x[:, :OBS], x[:, OBS:])  # (C, B, N)
            loss = sac_qr.quantile_huber_loss(quantiles, target.expand(2, -1, -1), taus.expand(2, BATCH, n))
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
            if step in marks:
                with torch.no_grad():
                    z = predict(test[:, :OBS], test[:, OBS:])  # (C, T, N)
                    mean_error = ((z.mean(-1) - q_test) ** 2).mean().item() / q_test.var().item()
                    spread = z - z.mean(-1, keepdim=True)
                    spread_error = ((spread - offsets) ** 2).mean().sqrt().item() / SIGMA
                cells.append(f"{mean_error:.3f} / {spread_error:.3f} / {sum(losses[-100:]) / 100:.3f}")
        rows.append([name] + cells + [f"{time.time() - start:.0f}"])
    header = ["critic"] + [f"step {m}: mean / spread / loss" for m in marks] + ["seconds"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)  # small matrices: one thread is as fast, and leaves the other core free
    sys.exit(main())
