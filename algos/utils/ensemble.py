"""The twin critics as one module: n parallel linear layers in one batched matmul, and a frozen view
of a module for the losses that read a critic without training it."""

import copy
import math
from typing import Optional

import torch
import torch.nn as nn


class EnsembleLinear(nn.Module):
    """n parallel linear layers, applied with one batched matrix product: (n, B, in) -> (n, B, out).

    The twin critics are one module so that each layer is one matmul for both (speed); each member
    is initialised as nn.Linear would be, independently.
    """

    def __init__(self, n: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, out_features).uniform_(-bound, bound))

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)


def frozen_view(module: nn.Module, members: Optional[int] = None) -> nn.Module:
    """`module` as a constant of a loss: a copy whose parameters are detached views of module's (the
    same storage: every optimiser step and checkpoint load shows through; no gradient reaches them),
    so gradients flow to its inputs only, without toggling requires_grad. members: only the first
    `members` critics of every (C, ...) ensemble parameter."""
    view = copy.deepcopy(module)
    for name, p in module.named_parameters():
        owner_name, _, attr = name.rpartition(".")
        owner = view.get_submodule(owner_name)
        del owner._parameters[attr]
        owner.register_buffer(attr, p.detach()[:members], persistent=False)
    return view
