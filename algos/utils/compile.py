"""--compile: the update functions compiled (inductor), and on CUDA each captured whole as one CUDA graph.

    compile_update(fn, enabled, device)   what a script calls for each of its update functions
    maybe_compile(fn, enabled)            torch.compile with a fallback to eager when compiling fails
    compiled_kernel(fn, enabled)          a part compiled on its own, opaque to its caller's graph

EVENTS records what happened ("compiled update_critic", "captured update_critic", "fallback ...")
so that a check (bench/speed/gpu_check.py) can tell a captured run from one that fell back to eager.
"""

import logging
import sys

import torch

EVENTS = []  # what compile_update, CapturedUpdate and maybe_compile did, in order


def maybe_compile(fn, enabled: bool):
    """torch.compile(fn) if enabled (mode None: on CUDA, CapturedUpdate makes the graph); should
    compiling fail (no C++ compiler, say), fn itself, with a warning."""
    if not enabled:
        return fn
    import torch._inductor.config  # here, not at the top: --help and a bad flag need no compiler (1-2 s)

    from utils.risk import keep_bisection_eager

    keep_bisection_eager()

    # on the CPU inductor's exp-based tanh runs 2x its default one (213 against 430 us for 2 x 256 x 256
    # floats on this project's AVX2 machine), within 2e-7 of torch.tanh; it changes no GPU code
    torch._inductor.config.cpp.use_decompose_tanh = True
    # dynamo says, once a run, that it ignores the optimisers' profiler hooks: nothing to act on
    logging.getLogger("torch._dynamo.variables.ctx_manager").setLevel(logging.ERROR)
    compiled = torch.compile(fn, dynamic=False)

    def call(*args):
        nonlocal compiled
        try:
            return compiled(*args)
        except Exception as e:  # a failure of fn itself raises again from the eager call below
            if compiled is fn:
                raise
            print(f"warning: --compile failed ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                  "running without it", file=sys.stderr)
            EVENTS.append(f"fallback to eager {getattr(fn, '__name__', fn)}: {type(e).__name__}")
            compiled = fn
            return fn(*args)

    return call


def compiled_kernel(fn, enabled: bool):
    """fn compiled on its own and called as one opaque op from a compiled caller (a graph break), or fn.

    The quantile Huber loss's pairwise (C, B, N, M) terms: inlined into the update's graph, inductor
    fused the target's computation into their loop (td3_iqn at N = 100: 17 against 45 steps/s)."""
    if not enabled:
        return fn
    return torch.compiler.disable(maybe_compile(fn, True), recursive=False)


def compile_update(fn, enabled: bool, device):
    """One update function as the run executes it: fn itself (--no-compile); torch.compile(fn) on
    the CPU; on CUDA torch.compile(fn) captured whole -- forward, backward and optimiser step -- as
    one CUDA graph, replayed at every call (CapturedUpdate). The optimisers must then be
    capturable (their step counts on the GPU), and only then: eager CUDA runs keep them off."""
    if not enabled:
        return fn
    EVENTS.append(f"compiled {fn.__name__}")
    compiled = maybe_compile(fn, True)
    return CapturedUpdate(compiled, fn.__name__) if device.type == "cuda" else compiled


class CapturedUpdate:
    """fn as one CUDA graph (the recipe of PyTorch's "whole-network capture"; LeanRL does the same):

    - the first WARMUP calls run fn on a side stream: they compile it, create the optimisers' state
      and cuBLAS's workspaces, and are real updates;
    - the next call copies its tensor arguments into static buffers and captures fn(*buffers) into a
      graph (work launched while capturing does not run), then replays it: that call's update;
    - every later call copies its arguments into the buffers and replays the graph: one launch.

    The outputs are the graph's static tensors, overwritten by the next replay: a caller that keeps
    one past the next call clones it. A capture that fails (a synchronisation inside fn, say) falls
    back to calling fn, with a warning and an EVENTS entry, never silently.
    """

    WARMUP = 3

    def __init__(self, fn, name: str):
        self.fn, self.name, self.calls, self.graph = fn, name, 0, None

    def __call__(self, *args):
        if self.graph is False:  # a failed capture: fn as it is, from now on
            return self.fn(*args)
        self.calls += 1
        if self.calls <= self.WARMUP:
            stream = torch.cuda.Stream()
            stream.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(stream):
                out = self.fn(*args)
            torch.cuda.current_stream().wait_stream(stream)
            return out
        if self.graph is None:
            self.static_inputs = [a.clone() for a in args]
            graph = torch.cuda.CUDAGraph()
            try:
                with torch.cuda.graph(graph):
                    self.static_outputs = self.fn(*self.static_inputs)
            except Exception as e:
                print(f"warning: capturing {self.name} as a CUDA graph failed ({type(e).__name__}: "
                      f"{str(e).splitlines()[0][:200]}); running it compiled, uncaptured", file=sys.stderr)
                EVENTS.append(f"fallback uncaptured {self.name}: {type(e).__name__}")
                self.graph = False
                return self.fn(*args)
            self.graph = graph
            EVENTS.append(f"captured {self.name}")
        for static, arg in zip(self.static_inputs, args):
            static.copy_(arg)
        self.graph.replay()
        return self.static_outputs
