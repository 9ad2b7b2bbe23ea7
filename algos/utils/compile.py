"""torch.compile of the update functions, with a fallback to eager when compiling fails."""

import logging
import sys


def maybe_compile(fn, enabled: bool, cuda_graphs: bool = False):
    """torch.compile(fn) if enabled, with mode="reduce-overhead" (CUDA graphs: the whole function one
    launch) when cuda_graphs; should compiling fail (no C++ compiler, say), fn itself, with a warning."""
    if not enabled:
        return fn
    import torch
    import torch._inductor.config  # here, not at the top: --help and a bad flag need no compiler (1-2 s)

    from utils.risk import keep_bisection_eager

    keep_bisection_eager()

    # on the CPU inductor's exp-based tanh runs 2x its default one (213 against 430 us for 2 x 256 x 256
    # floats on this project's AVX2 machine), within 2e-7 of torch.tanh; it changes no GPU code
    torch._inductor.config.cpp.use_decompose_tanh = True
    # dynamo says, once a run, that it ignores the optimisers' profiler hooks: nothing to act on
    logging.getLogger("torch._dynamo.variables.ctx_manager").setLevel(logging.ERROR)
    compiled = torch.compile(fn, dynamic=False, mode="reduce-overhead" if cuda_graphs else None)

    def call(*args):
        nonlocal compiled
        try:
            return compiled(*args)
        except Exception as e:  # a failure of fn itself raises again from the eager call below
            if compiled is fn:
                raise
            print(f"warning: --compile failed ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                  "running without it", file=sys.stderr)
            compiled = fn
            return fn(*args)

    return call


def compiled_kernel(fn, enabled: bool):
    """fn compiled on its own and called as one opaque op from a compiled caller (a graph break), or fn.

    The quantile Huber loss's pairwise (C, B, N, M) terms: inlined into the update's graph, inductor
    fused the target's computation into their loop (td3_iqn at N = 100: 17 against 45 steps/s)."""
    if not enabled:
        return fn
    import torch

    return torch.compiler.disable(maybe_compile(fn, True), recursive=False)
