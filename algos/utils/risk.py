"""Risk-sensitive policies (--risk): the distortions beta of fractions and their inverses.

The actor of a script maximises a distorted expectation of the return,
Q_beta(s, a) = E_{tau ~ U(0, 1)}[F^-1_{Z(s, a)}(beta(tau))], instead of Q; what the critic learns is
unchanged. Each script computes Q_beta for its own critic (its `risk_q_value`) from these functions.
"""

import math
from typing import Optional

import torch

RISK_PARAMS = {"cvar": 0.25, "wang": -0.75, "cpw": 0.71, "power": -2.0}  # --risk-param's defaults
CPW_MIN = 0.28  # below it, cpw's beta is not increasing (not a distortion of fractions)


def distortion(taus: torch.Tensor, risk: str, eta: float) -> torch.Tensor:
    """The distortion beta of fractions (Dabney et al. 2018, IQN, "Risk-sensitive reinforcement learning"):

        neutral  beta(tau) = tau
        cvar     beta(tau) = eta * tau                                        eta in (0, 1]
        wang     beta(tau) = Phi(Phi^-1(tau) + eta)                           eta < 0 averse, > 0 seeking
        cpw      beta(tau) = tau^eta / (tau^eta + (1 - tau)^eta)^(1 / eta)    eta in [0.28, 10]
        power    beta(tau) = tau^(1 / (1 + |eta|))         if eta >= 0        (seeking)
                             1 - (1 - tau)^(1 / (1 + |eta|))  if eta < 0      (averse)

    taus (...) in [0, 1] -> (...) in [0, 1], increasing, beta(0) = 0, beta(1) = 1.
    """
    if risk == "neutral":
        return taus
    if risk == "cvar":
        return eta * taus
    if risk == "wang":
        return torch.special.ndtr(torch.special.ndtri(taus) + eta)
    if risk == "cpw":
        up, down = taus.pow(eta), (1 - taus).pow(eta)
        return up / (up + down).pow(1 / eta)
    if eta >= 0:
        return taus.pow(1 / (1 + eta))
    return 1 - (1 - taus).pow(1 / (1 - eta))


def distortion_inverse(u: torch.Tensor, risk: str, eta: float) -> torch.Tensor:
    """G = beta^-1, the distribution function of beta(U), U ~ U(0, 1): P(beta(U) <= u) = G(u).

        neutral  G(u) = u
        cvar     G(u) = min(u / eta, 1)
        wang     G(u) = Phi(Phi^-1(u) - eta)
        cpw      G(u) = the t with beta(t) = u: bisection, 48 halvings in float64 (no closed form)
        power    G(u) = u^(1 + |eta|) (eta >= 0),  1 - (1 - u)^(1 + |eta|) (eta < 0)

    u (...) in [0, 1] -> (...) in [0, 1], with G(0) = 0 and G(1) = 1.
    """
    if risk == "neutral":
        return u
    if risk == "cvar":
        return (u / eta).clamp(max=1.0)
    if risk == "wang":
        return torch.special.ndtr(torch.special.ndtri(u) - eta)
    if risk == "power":
        return u.pow(1 + eta) if eta >= 0 else 1 - (1 - u).pow(1 - eta)
    return cpw_inverse(u, eta)


def cpw_inverse(u: torch.Tensor, eta: float) -> torch.Tensor:
    """G(u) for cpw: the t in [0, 1] with beta(t) = u, by bisection (beta is increasing), in float64."""
    target = u.double()
    lo, hi = torch.zeros_like(target), torch.ones_like(target)
    for _ in range(48):  # keep the half whose ends straddle u
        mid = (lo + hi) / 2
        below = distortion(mid, "cpw", eta) < target
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    t = torch.where(target <= 0, 0.0, torch.where(target >= 1, 1.0, (lo + hi) / 2))
    return t.to(u.dtype)


def keep_bisection_eager():
    """Under --compile (utils.compile calls this), cpw_inverse stays eager, a graph break: compiled
    (FQF's actor update weighs the proposed fractions) its 48 halvings unroll into a graph that
    takes minutes to compile. Not a decorator: that would import the compiler in every script's
    start, --help included (1.5 s)."""
    global cpw_inverse
    if not hasattr(cpw_inverse, "_torchdynamo_disable"):
        cpw_inverse = torch.compiler.disable(cpw_inverse)


def staircase_weights(taus: torch.Tensor, risk: str, eta: float) -> torch.Tensor:
    """The weight of each step of a staircase quantile function in Q_beta, exactly:

        F^-1(v) = theta_i for v in [tau_i, tau_{i+1})   =>   Q_beta = sum_i w_i theta_i,
        w_i = P(tau_i <= beta(U) < tau_{i+1}) = G(tau_{i+1}) - G(tau_i),  i = 0..N-1

    taus (..., N+1) from tau_0 = 0 to tau_N = 1 -> (..., N), each w_i >= 0, summing to 1
    (neutral: the widths tau_{i+1} - tau_i).
    """
    g = distortion_inverse(taus, risk, eta)
    return g[..., 1:] - g[..., :-1]


def risk_parameter(risk: str, risk_param: Optional[float]) -> Optional[float]:
    """eta of --risk: --risk-param, else the distortion's default (None when neutral)."""
    return risk_param if risk_param is not None else RISK_PARAMS.get(risk)


def check_risk(risk: str, risk_param: Optional[float]) -> Optional[str]:
    """What is wrong with --risk / --risk-param, as one sentence, or None."""
    if risk not in ("neutral", *RISK_PARAMS):  # checked here, not by tyro: one line, not a box
        return f"unknown --risk {risk!r}: choose neutral, cvar, wang, cpw or power"
    if risk == "neutral" and risk_param is not None:
        return "--risk-param needs a distortion: --risk cvar, wang, cpw or power"
    eta = risk_parameter(risk, risk_param)
    if eta is not None and not math.isfinite(eta):
        return f"--risk-param must be a finite number, got {eta}"
    if risk == "cvar" and not 0 < eta <= 1:
        return f"--risk cvar needs --risk-param in (0, 1] (the share of the lower tail), got {eta}"
    if risk == "cpw" and not CPW_MIN <= eta <= 10:
        return f"--risk cpw needs --risk-param in [{CPW_MIN}, 10] (below {CPW_MIN} its beta is not increasing), got {eta}"
    return None
