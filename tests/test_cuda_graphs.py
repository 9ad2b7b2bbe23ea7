"""--compile on CUDA: each update function captured whole as one CUDA graph (utils.compile's
CapturedUpdate), computing what eager computes. The CUDA tests skip, saying why, without a GPU;
bench/speed/gpu_check.py runs them on one."""

import pytest
import torch
import torch._inductor.config

from tests.conftest import load_algo, tiny_for

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(),
                                reason="needs a CUDA GPU: torch.cuda.is_available() is False here")
# 30 updates after 50 random steps: past the 3 warm-up calls, the capture and many replays
SHORT = dict(env="Pendulum-v1", total_timesteps=80, learning_starts=50, eval_freq=80, log_freq=10, cuda=True)


def test_on_the_cpu_compile_update_compiles_and_captures_nothing():
    from utils import compile as compiling

    def update(x):
        return 2 * x

    assert compiling.compile_update(update, False, torch.device("cpu")) is update
    compiled = compiling.compile_update(update, True, torch.device("cpu"))
    assert not isinstance(compiled, compiling.CapturedUpdate)
    assert compiled(torch.tensor(3.0)).item() == 6.0
    assert "compiled update" in compiling.EVENTS


@needs_cuda
@pytest.mark.parametrize("name", ["td3_qr", "sac_qr", "sac_iqn", "td3_fqf"])
def test_captured_update_matches_eager_on_cuda(name, tmp_path, capsys):
    from utils import compile as compiling

    m = load_algo(name)
    models = {}
    for compiled in (False, True):
        compiling.EVENTS.clear()
        run_name = "compiled" if compiled else "eager"
        with torch._inductor.config.patch(fallback_random=True):
            m.train(m.Args(**dict(tiny_for(name), **SHORT, compile=compiled, output_dir=str(tmp_path), run_name=run_name)))
        models[compiled] = torch.load(tmp_path / run_name / "model.pt", weights_only=True)
        if compiled:
            captured = [e for e in compiling.EVENTS if e.startswith("captured")]
            assert captured == ["captured update_critic", "captured update_actor", "captured update_target"], compiling.EVENTS
    err = capsys.readouterr().err
    assert "failed" not in err, err
    for net in ("actor", "critic"):
        for key in models[False][net]:
            torch.testing.assert_close(models[True][net][key], models[False][net][key], rtol=1e-4, atol=1e-5)


@needs_cuda
def test_eager_cuda_optimisers_are_not_capturable(tmp_path, monkeypatch):
    """capturable only where a graph is captured: eager CUDA runs keep the plain Adam step."""
    m = load_algo("sac_qr")
    seen = []
    adam = torch.optim.Adam

    def recording_adam(*args, **kwargs):
        seen.append(kwargs.get("capturable"))
        return adam(*args, **kwargs)

    monkeypatch.setattr(m.torch.optim, "Adam", recording_adam)
    for compiled in (False, True):
        seen.clear()
        m.train(m.Args(**dict(tiny_for("sac_qr"), **SHORT, compile=compiled, output_dir=str(tmp_path), run_name=str(compiled))))
        assert seen == [compiled] * 3, seen
