"""Compiled LM blocks of the latent step and the flights' reuse of weight casts."""

import dataclasses
import logging

import pytest
import torch
from transformers import Gemma3TextConfig
from transformers.models.gemma3.modeling_gemma3 import Gemma3MLP, Gemma3RMSNorm

from compass_rl import precision
from compass_rl.language.engines import EngineConfig, engine_config, make_engine
from compass_rl.language import lm_kernels
from compass_rl.modules import MastConfig, make_backbone
from compass_rl.modules.reasoner import LMReasoner

ROBOTS = lm_kernels.MIN_ROWS // 2  # the smallest step that runs compiled


def reasoner(kernels: str, dtype: str = "float32") -> LMReasoner:
    engine = make_engine(dataclasses.replace(engine_config("tiny"), dtype=dtype,
                                             kernels=kernels))
    r = LMReasoner(engine=engine)
    r.set_programs([engine.prompt_ids("go east"), engine.prompt_ids("stop here")])
    return r


def step_inputs(r: LMReasoner, robots: int = ROBOTS):
    gen = torch.Generator().manual_seed(0)
    return (torch.randn(robots, r.embedding_dim, generator=gen),
            torch.arange(robots) % r.num_programs)


def test_kernels_setting_is_checked_and_auto_compiles_on_the_cpu():
    with pytest.raises(ValueError, match=r"engine.kernels='fast' is unknown: choose one of"):
        EngineConfig(name="x", kind="tiny", kernels="fast")
    assert precision.resolve_kernels("auto", "cpu") and not precision.resolve_kernels(
        "auto", "cuda")
    assert not precision.resolve_kernels("eager", "cpu")
    assert make_engine(engine_config("tiny")).compiled_kernels
    assert not make_engine(dataclasses.replace(engine_config("tiny"),
                                               kernels="eager")).compiled_kernels


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_compiled_step_matches_the_eager_step(dtype, monkeypatch):
    calls = []
    compiled = lm_kernels._compiled
    monkeypatch.setattr(lm_kernels, "_compiled", lambda fn: calls.append(fn) or compiled(fn))
    eager, fast = reasoner("eager", dtype), reasoner("compiled", dtype)
    f, index = step_inputs(fast)
    with torch.no_grad():
        want, got = eager.step(f, index), fast.step(f, index)
    assert lm_kernels._gated_mlp in calls and lm_kernels._norm_weight_after_cast in calls
    cosine = torch.nn.functional.cosine_similarity(got, want, dim=-1)
    if dtype == "float32":
        assert torch.allclose(got, want, atol=1e-4, rtol=1e-4)
    else:
        assert cosine.min() > precision.BF16_STEP_COSINE


def test_small_steps_gradients_and_other_forwards_run_eager(monkeypatch):
    calls = []
    monkeypatch.setattr(lm_kernels, "_compiled", lambda fn: calls.append(fn) or fn)
    fast, eager = reasoner("compiled"), reasoner("eager")
    f, index = step_inputs(fast, robots=ROBOTS - 1)
    with torch.no_grad():
        fast.step(f, index)  # below MIN_ROWS
        fast.full_forward(f[:2], [fast.cache.programs[0]] * 2)
    f, index = step_inputs(fast)
    leaf = f.clone().requires_grad_(True)
    fast.step(leaf, index).square().sum().backward()
    assert calls == []
    ref = f.clone().requires_grad_(True)
    eager.step(ref, index).square().sum().backward()
    assert torch.allclose(leaf.grad, ref.grad, atol=1e-5)


def test_a_compiler_failure_falls_back_to_eager_with_one_warning(monkeypatch, caplog):
    def broken(fn):
        def run(*args):
            raise RuntimeError("no C++ compiler found")
        return run

    monkeypatch.setattr(lm_kernels, "_compiled", broken)
    monkeypatch.setattr(lm_kernels, "_failed", [])
    fast, eager = reasoner("compiled"), reasoner("eager")
    f, index = step_inputs(fast)
    with torch.no_grad(), caplog.at_level(logging.WARNING, logger=lm_kernels.__name__):
        got = fast.step(f, index)
        fast.step(f, index)
        want = eager.step(f, index)
    assert torch.equal(got, want)
    warnings = [r for r in caplog.records if "compiled LM kernels are off" in r.message]
    assert len(warnings) == 1 and "engine.kernels=eager" in warnings[0].message


def test_gemma_blocks_compile_to_the_same_arithmetic():
    config = Gemma3TextConfig(hidden_size=64, intermediate_size=128, num_attention_heads=2,
                              num_key_value_heads=1, head_dim=32, num_hidden_layers=1)
    torch.manual_seed(0)
    norm, mlp = Gemma3RMSNorm(64), Gemma3MLP(config)
    torch.nn.init.normal_(norm.weight, std=0.3)
    assert lm_kernels.install(torch.nn.ModuleList([norm, mlp])) == {
        "rms_norm": 1, "gated_mlp": 1, "int8_linear": 0}
    x = torch.randn(600, 64).bfloat16()
    norm.bfloat16(), mlp.bfloat16()
    with torch.no_grad():
        want = mlp(norm(x)).float()  # outside lm_kernels.active: transformers' forwards
        with lm_kernels.active():
            got = mlp(norm(x)).float()
    assert torch.nn.functional.cosine_similarity(got, want, dim=-1).min() > 0.999


def test_reused_weight_casts_change_no_result_and_no_float32_op():
    policy = make_backbone(MastConfig(hidden=64, heads=4, layers=2), context_dim=16, obs_dim=5)
    policy.compute_dtype = torch.bfloat16
    gen = torch.Generator().manual_seed(0)
    ctx, obs = torch.randn(1, 40, 16, generator=gen), torch.randn(1, 40, 5, generator=gen)
    pos = torch.randn(1, 40, 2, generator=gen) * 4
    a, b = torch.randn(8, 8), torch.randn(8, 8)
    with torch.no_grad():
        want = [policy.tokens(ctx, obs, pos) for _ in range(2)]
        with precision.reuse_weight_casts():
            got = [policy.tokens(ctx, obs, pos) for _ in range(2)]
            assert (a @ b).dtype == torch.float32  # outside an autocast region: untouched
    assert all(torch.equal(g, w) for g, w in zip(got, want))


def test_an_error_of_the_inputs_is_raised_and_keeps_compilation_on(monkeypatch):
    from transformers.models.llama.modeling_llama import LlamaRMSNorm

    monkeypatch.setattr(lm_kernels, "_failed", [])
    norm = LlamaRMSNorm(8)
    lm_kernels.install(torch.nn.ModuleList([norm]))
    with torch.no_grad(), lm_kernels.active(), pytest.raises(RuntimeError):
        norm(torch.randn(4, 5))  # the weight has 8 entries: the eager forward's error
    assert lm_kernels._failed == []


def test_warm_up_compiles_the_flight_step_ahead_and_only_where_it_compiles(monkeypatch):
    calls = []
    monkeypatch.setattr(lm_kernels, "_compiled", lambda fn: calls.append(fn) or fn)
    reasoner("eager").warm_up(ROBOTS)
    fast = reasoner("compiled")
    fast.warm_up(ROBOTS - 1)  # a step this small runs eager
    assert calls == []
    fast.warm_up(ROBOTS)
    assert lm_kernels._gated_mlp in calls


def test_changing_fleet_sizes_compile_a_few_graphs_and_match_eager():
    """Each block compiles for its first shape and once more with the changed sizes
    symbolic, so a run over many fleet sizes stays compiled instead of exhausting dynamo's
    recompile limit (8 per block) and falling back to eager."""
    from torch._dynamo.utils import counters

    fast, eager = reasoner("compiled"), reasoner("eager")
    before = counters["stats"]["unique_graphs"]
    with torch.no_grad():
        for robots in (ROBOTS, ROBOTS + 40, ROBOTS + 104, 2 * ROBOTS, 3 * ROBOTS):
            f, index = step_inputs(fast, robots)
            assert torch.allclose(fast.step(f, index), eager.step(f, index), atol=1e-4,
                                  rtol=1e-4)
    assert counters["stats"]["unique_graphs"] - before <= 6
