"""``maqp.models.execution``: the measured choice of how a network runs (stubbed timings: the rule; real ones: the
outputs check), and its cache."""

from __future__ import annotations

import json

import pytest
import torch

from maqp.errors import ConfigError
from maqp.models import create_model
from maqp.models.execution import PRECISIONS, choose_execution, cpu_model, probe_execution

SHAPE = (1, 4, 16, 16)


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return create_model("grconvnet", in_channels=4, channel_size=4).eval()


def stub(times_ms):
    """A ``measure`` that returns fixed times per variant (the outputs are still computed for real)."""
    return lambda name, fn: times_ms[name] / 1000.0


CANDS = ["fp32", "channels_last", "bf16", "bf16_channels_last"]
FAST = ["fp32", "channels_last"]  # bf16 is emulated (slow) on AVX2-only CPUs: only where the test needs it


def test_never_slower_than_fp32_nchw(net):
    # every other candidate slower: fp32 NCHW is kept
    c = probe_execution(net, SHAPE, candidates=CANDS, repeats=2, warmup=0,
                        measure=stub({"fp32": 10, "channels_last": 12, "bf16": 300, "bf16_channels_last": 200}))
    assert c.variant == "fp32" and c.probe["bf16"]["ratio"] == pytest.approx(30.0)
    # faster by less than min_gain: noise, fp32 kept
    c = probe_execution(net, SHAPE, candidates=FAST, repeats=2, warmup=0, min_gain=0.05,
                        measure=stub({"fp32": 10, "channels_last": 9.7}))
    assert c.variant == "fp32"
    c = probe_execution(net, SHAPE, candidates=FAST, repeats=2, warmup=0,
                        measure=stub({"fp32": 10, "channels_last": 7}))
    assert c.variant == "channels_last" and c.probe["channels_last"]["ok"]


@pytest.mark.slow
def test_bf16_only_when_faster_and_within_tolerance(net):
    fast_bf16 = stub({"fp32": 10, "channels_last": 9, "bf16": 3, "bf16_channels_last": 2.5})
    c = probe_execution(net, SHAPE, candidates=CANDS, repeats=1, warmup=0, atol=1e9, measure=fast_bf16)
    assert c.variant == "bf16_channels_last"
    # bf16 is off fp32 by ~1e-3..1e-2 on these maps: with a tolerance tighter than that it is never chosen
    c = probe_execution(net, SHAPE, candidates=CANDS, repeats=1, warmup=0, atol=1e-6, measure=fast_bf16)
    assert c.probe["bf16"]["max_abs_err"] > 1e-6 and not c.probe["bf16"]["ok"]
    assert c.variant != "bf16" and c.variant != "bf16_channels_last"
    assert c.probe["channels_last"]["max_abs_err"] < 1e-4  # the same arithmetic, another memory layout


def test_a_failing_variant_is_reported_not_chosen(net, monkeypatch):
    import maqp.models.execution as ex

    real = ex._runner

    def runner(model, spec, x):
        if spec.autocast:
            raise RuntimeError("no bf16 kernels here")
        return real(model, spec, x)

    monkeypatch.setattr(ex, "_runner", runner)
    c = probe_execution(net, SHAPE, candidates=CANDS, repeats=1, warmup=0,
                        measure=stub({"fp32": 10, "channels_last": 11, "bf16": 1, "bf16_channels_last": 1}))
    assert c.variant == "fp32" and "no bf16 kernels" in c.probe["bf16"]["error"]
    assert "bf16 failed" in c.summary()


def test_cache_per_machine_and_network(net, tmp_path):
    path = tmp_path / "execution.json"
    calls = []

    def measure(name, fn):
        calls.append(name)
        return {"fp32": 10, "channels_last": 6}[name] / 1000

    kw = {"cache_path": path, "repeats": 1, "measure": measure, "candidates": FAST}
    a = choose_execution(net, SHAPE, **kw)
    assert a.how == "probe" and a.variant == "channels_last" and a.key["cpu"] == cpu_model()
    n = len(calls)
    b = choose_execution(net, SHAPE, **kw)
    assert b.how == "cache" and b.variant == "channels_last" and len(calls) == n
    c = choose_execution(net, (1, 4, 24, 24), **kw)  # another input size
    assert c.how == "probe" and len(json.loads(path.read_text())) == 2
    path.write_text("{not json")
    assert choose_execution(net, SHAPE, **kw).how == "probe"
    f = choose_execution(net, SHAPE, "bf16", cache_path=path)
    assert f.how == "forced" and f.spec.autocast == "bf16" and "auto" in PRECISIONS
    with pytest.raises(ConfigError, match="precision"):
        choose_execution(net, SHAPE, "int8", cache_path=path)
