"""Forced fractions (IQN's --tau-sampling, --tau-sampling-target): the distribution the critic's
training (or target) fractions are drawn from, instead of U(0, 1) -- the paper's open question of
whether the fractions a critic is trained at matter. Uniform, the default, is the method itself.
"""

import math

import torch

from utils.checks import UserError

CLUSTER_JITTER = 0.01  # half-width of the uniform jitter around each centre of --tau-sampling clustered:K


def parse_tau_sampling(text: str, flag: str = "--tau-sampling"):
    """'uniform' -> ("uniform", ()), 'beta:A,B' -> ("beta", (A, B)), 'clustered:K' -> ("clustered", (K,));
    anything else (or A, B not positive, K below 1) is a UserError naming `flag`."""
    kind, _, rest = text.partition(":")
    try:
        if kind == "uniform" and not rest:
            return "uniform", ()
        if kind == "beta":
            a, b = (float(x) for x in rest.split(","))
            if a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b):
                return "beta", (a, b)
            raise UserError(f"{flag} beta:A,B needs A > 0 and B > 0, got {text!r}")
        if kind == "clustered" and int(rest) >= 1:
            return "clustered", (int(rest),)
    except ValueError:
        pass
    raise UserError(f"unknown {flag} {text!r}: uniform, beta:A,B (e.g. beta:0.3,0.3) or clustered:K (e.g. clustered:3)")


def fraction_sampler(text: str, seed: int, device=None):
    """The distribution of fractions `text` names (parse_tau_sampling), as a function shape -> fractions
    strictly inside (0, 1); None for uniform (draw_fractions' own draws, stratified pool included):

        beta:A,B     tau ~ Beta(A, B)
        clustered:K  tau = c_k + U(-0.01, 0.01), k uniform over 0..K-1, the centres c_k ~ U(0.01, 0.99)
                     drawn once from `seed` (the same on a resumed run)
    """
    kind, params = parse_tau_sampling(text)
    eps = torch.finfo(torch.float32).eps
    if kind == "uniform":
        return None
    if kind == "beta":
        beta = torch.distributions.Beta(torch.tensor(params[0], device=device), torch.tensor(params[1], device=device))
        return lambda shape: beta.sample(shape).clamp_(eps, 1 - eps)
    generator = torch.Generator().manual_seed(seed)
    low, high = CLUSTER_JITTER, 1 - CLUSTER_JITTER
    centres = (low + (high - low) * torch.rand(params[0], generator=generator)).to(device)

    def clustered(shape):
        k = torch.randint(len(centres), shape, device=device)
        jitter = (2 * torch.rand(shape, device=device) - 1) * CLUSTER_JITTER
        return (centres[k] + jitter).clamp_(eps, 1 - eps)

    return clustered
