"""The variance the fractions of each --fraction-sampling scheme give the IQN critic's gradient.

    python bench/experiments/fraction_variance.py [--n-quantiles "7 51 100"] [--draws 200] [--script sac_iqn] [--batch-seed 1]

The question of issue 11: with one set of fractions shared by the batch, the rows' errors are
correlated and the batch average no longer reduces them. The check:
1. the script's own critic (ImplicitQuantileCritics, default sizes) is fitted, with per-row
   fractions, to a known state-dependent Gaussian Z(s, a) ~ N(mu(s, a), sigma(s, a)^2), so that it is
   roughly calibrated, as a critic is during training;
2. on one fixed batch, with the fitted critic as its own target (r = 0, gamma = 1, s' = s, a' = a:
   the target atoms are its quantiles at the target's fractions), the critic loss's gradient is
   drawn `--draws` times, each time with fresh prediction and target fractions of the scheme;
3. the variance of that gradient (the trace of its covariance over the draws: the sum over all
   weights of their variance) per scheme, relative to per-row IQN's. Data and weights are the same
   for every scheme: only the fractions vary.
So the ratios are the fractions' share of the gradient's variance alone, from one fixed batch: the
variance a minibatch adds during training, which every scheme has alike, is not in them, and they
move with the batch drawn (--batch-seed). A review that re-ran the defaults with other batches
found pool 0.97-1.01x at N = 7 and 1.04-1.43x at N = 51, shared 65-81x.
Prints a Markdown table. tests/test_fraction_schemes.py runs the same check on a small critic.
"""

import argparse
import os
import sys

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if ROOT not in sys.path:  # run as a file: the project root on the path, for `import bench.*`
    sys.path.insert(0, ROOT)
from bench.paths import load_algo  # noqa: E402

SCHEMES = ["per-row", "pool", "shared"]


def true_distribution(obs, actions):
    """mu(s, a), sigma(s, a) of the known Gaussian return: (B, S), (B, A) -> (B,), (B,)."""
    return torch.sin(obs[:, 0]) + actions[:, 0], 0.6 + 0.4 * torch.tanh(obs[:, 1])


def fitted_critic(m, obs_dim=8, act_dim=2, hidden=256, embedding=256, fit_steps=300, batch=256, n=16, seed=0):
    """The script's critic after `fit_steps` Adam steps of per-row quantile regression on N(mu, sigma^2) samples."""
    torch.manual_seed(seed)
    critic = m.ImplicitQuantileCritics(obs_dim, act_dim, hidden, embedding, 64, 2)
    opt = torch.optim.Adam(critic.parameters(), lr=1e-3)
    for _ in range(fit_steps):
        obs, actions = torch.randn(batch, obs_dim), torch.rand(batch, act_dim) * 2 - 1
        mu, sigma = true_distribution(obs, actions)
        target = mu.unsqueeze(-1) + sigma.unsqueeze(-1) * torch.randn(batch, n)  # (B, M) samples of Z
        taus = m.sample_fractions(n, rows=batch)
        loss = m.quantile_huber_loss(critic(obs, actions, taus), target, taus)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return critic


def gradient_variance(m, critic, scheme, n, draws=200, batch=256, pool_size=128, obs_dim=8, act_dim=2, seed=1):
    """Trace of the covariance, over `draws` draws of the fractions, of the critic loss's gradient on
    one fixed batch (drawn from `seed`, as are the fractions): the fractions' share of its variance."""
    torch.manual_seed(seed)
    obs, actions = torch.randn(batch, obs_dim), torch.rand(batch, act_dim) * 2 - 1
    grads = []
    for _ in range(draws):
        with torch.no_grad():  # the critic is its own target: atoms at the target's fresh fractions
            next_quantiles = critic(obs, actions, *m.draw_fractions(scheme, batch, n, pool_size))  # (C, B, N')
            target = m.lower_critic_atoms(next_quantiles, next_quantiles.mean(-1))  # (B, N')
        taus, index = m.draw_fractions(scheme, batch, n, pool_size)
        loss = m.quantile_huber_loss(critic(obs, actions, taus, index), target, m.row_fractions(taus, index)) * 2
        critic.zero_grad()
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in critic.parameters()]))
    grads = torch.stack(grads)  # (draws, n_weights)
    return grads.var(0).sum().item()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--script", default="sac_iqn", help="td3_iqn or sac_iqn (the same critic)")
    p.add_argument("--n-quantiles", default="7 51 100")
    p.add_argument("--draws", type=int, default=200)
    p.add_argument("--fit-steps", type=int, default=300)
    p.add_argument("--pool", type=int, default=128)
    p.add_argument("--batch-seed", type=int, default=1,
                   help="seed of the one fixed batch (and of the fractions' draws); the ratios move with it")
    args = p.parse_args()
    m = load_algo(args.script)
    critic = fitted_critic(m, fit_steps=args.fit_steps)
    ns = [int(n) for n in args.n_quantiles.split()]
    table = {}
    for n in ns:
        exact = gradient_variance(m, critic, "per-row", n, args.draws, pool_size=args.pool, seed=args.batch_seed)
        for scheme in SCHEMES:
            v = exact if scheme == "per-row" else gradient_variance(m, critic, scheme, n, args.draws, pool_size=args.pool,
                                                                    seed=args.batch_seed)
            table[(scheme, n)] = v / exact
            print(f"{scheme} N={n}: fractions' variance {v:.4g} ({v / exact:.2f}x per-row)", file=sys.stderr, flush=True)
    print(f"The fractions' share of the critic gradient's variance, on one fixed batch (batch seed "
          f"{args.batch_seed}), relative to per-row IQN's ({args.script}'s critic, 2 x 256, E = 256, B = 256, "
          f"{args.draws} draws of the fractions, pool P = {args.pool})\n")
    print("| --fraction-sampling | " + " | ".join(f"N = {n}" for n in ns) + " |")
    print("|---|" + "---|" * len(ns))
    for scheme in SCHEMES:
        print(f"| {scheme} | " + " | ".join(f"{table[(scheme, n)]:.2f}" for n in ns) + " |")
    print("\nOnly the fractions are redrawn (the batch and the weights stay fixed): the variance the minibatch "
          "adds in training, the same for every scheme, is not in these ratios, and they move with the batch "
          "(--batch-seed).")


if __name__ == "__main__":
    main()
