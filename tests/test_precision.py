"""The dtype switch: what ``auto`` resolves to, bf16 LMs, autocast backbones that still learn."""

import dataclasses
from pathlib import Path

import pytest
import torch

from compass_rl import precision
from compass_rl.language.engines import EngineConfig, engine_config, make_engine
from compass_rl.modules import backbone_config, make_backbone
from compass_rl.modules.reasoner import LMReasoner
from compass_rl.precision import DTYPE_CHOICES, native_bf16, resolve_dtype
from compass_rl.policies import PolicySpec, build_policy
from compass_rl.config import FeedbackConfig, ModelConfig, ReaderConfig


def test_auto_is_bf16_exactly_where_the_hardware_has_it(monkeypatch):
    assert resolve_dtype("auto") == (torch.bfloat16 if native_bf16() else torch.float32)
    assert resolve_dtype("float32") == torch.float32
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    assert not native_bf16("cpu")
    assert resolve_dtype("auto", "cpu") == torch.float32
    assert not native_bf16("meta")


def _bf16_units(monkeypatch, present: bool):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: present)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    precision._warn_emulated_bf16.cache_clear()


def test_bf16_asked_for_on_a_cpu_that_emulates_it_warns_once(monkeypatch, recwarn):
    _bf16_units(monkeypatch, present=False)
    with pytest.warns(RuntimeWarning, match="emulates its matmuls.*set the dtype to auto"):
        assert resolve_dtype("bfloat16") == torch.bfloat16
    resolve_dtype("bfloat16")
    assert not [w for w in recwarn if "emulates" in str(w.message)]  # once per process
    assert precision.benchmark_dtypes() == "float32"
    assert "bfloat16 not run" in precision.skipped_dtypes_note(["float32"])
    assert precision.skipped_dtypes_note(["float32", "bfloat16"]) == ""
    _bf16_units(monkeypatch, present=True)
    recwarn.clear()
    assert resolve_dtype("bfloat16") == torch.bfloat16 and resolve_dtype("float32")
    assert not [w for w in recwarn if "emulates" in str(w.message)]
    assert precision.benchmark_dtypes() == "float32,bfloat16"
    assert precision.skipped_dtypes_note(["float32"]) == ""


def test_precision_flights_refuse_emulated_bf16_before_loading_anything(monkeypatch, tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "precision_flights", Path(__file__).parents[1] / "benchmarks" / "precision_flights.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    _bf16_units(monkeypatch, present=False)
    with pytest.raises(SystemExit, match="emulates bfloat16.*pass --emulated"):
        bench.main([str(tmp_path / "missing.pt")])


def test_unknown_dtypes_are_refused_with_the_choices():
    with pytest.raises(ValueError, match="choose one of"):
        resolve_dtype("float8")
    with pytest.raises(ValueError, match=r"engine.dtype='int4' is unknown"):
        EngineConfig(name="x", kind="tiny", dtype="int4")
    assert DTYPE_CHOICES[0] == "auto"
    assert engine_config("smollm2").dtype == "auto"


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_engine_dtype_covers_weights_prefix_cache_and_step(dtype):
    engine = make_engine(dataclasses.replace(engine_config("tiny"), dtype=dtype))
    want = getattr(torch, dtype)
    assert {p.dtype for p in engine.model.parameters()} == {want}
    assert "dtype" not in engine.identity  # one trace store serves every dtype
    reasoner = LMReasoner(engine=engine)
    reasoner.set_programs([engine.prompt_ids("go east"), engine.prompt_ids("stop")])
    assert {t.dtype for t in (*reasoner.prefix.keys, *reasoner.prefix.values)} == {want}
    assert reasoner.goal.dtype == torch.float32  # the optimiser's master copy
    f = torch.zeros(3, engine.hidden_size, requires_grad=True)
    z = reasoner.step(f, torch.tensor([0, 1, 1]))
    assert z.dtype == torch.float32
    z.square().sum().backward()
    assert reasoner.goal.grad.dtype == torch.float32 and reasoner.goal.grad.abs().sum() > 0


def _fit(backbone, dtype, steps=40):
    """Regress a fixed target from a fixed scene; returns the loss before and after."""
    gen = torch.Generator().manual_seed(0)
    pos = torch.rand(4, 32, 2, generator=gen) * 12
    obs, ctx = torch.randn(4, 32, 5, generator=gen), torch.randn(4, 32, 3, generator=gen)
    target = torch.randn(4, 32, 2, generator=gen)
    backbone.compute_dtype = dtype
    opt = torch.optim.AdamW(backbone.parameters(), lr=3e-3)
    losses = []
    for _ in range(steps):
        loss = (backbone.act(backbone.tokens(ctx, obs, pos)) - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses[0], losses[-1]


@pytest.mark.parametrize("name", ["mast", "gnn", "mlp"])
def test_autocast_backbones_match_fp32_and_learn_as_well(name):
    settings = {"hidden": 64, "layers": 2, **({"heads": 4} if name == "mast" else {})}
    gen = torch.Generator().manual_seed(1)
    pos = torch.rand(2, 300, 2, generator=gen) * 35
    obs, ctx = torch.randn(2, 300, 5, generator=gen), torch.randn(2, 300, 3, generator=gen)
    backbone = make_backbone(backbone_config(name, settings), context_dim=3, obs_dim=5)
    with torch.no_grad():
        ref = backbone.act(backbone.tokens(ctx, obs, pos))
        backbone.compute_dtype = torch.bfloat16
        low = backbone.act(backbone.tokens(ctx, obs, pos))
    assert low.dtype == torch.float32
    assert (low - ref).abs().max() < 0.05 * ref.abs().max()
    results = {}
    for dtype in (torch.float32, torch.bfloat16):
        fresh = make_backbone(backbone_config(name, settings), context_dim=3, obs_dim=5)
        results[dtype] = _fit(fresh, dtype)
        assert {p.dtype for p in fresh.parameters()} == {torch.float32}
    for dtype, (first, last) in results.items():
        assert last < 0.5 * first, (dtype, first, last)
    assert results[torch.bfloat16][1] < 1.5 * results[torch.float32][1] + 1e-3


def test_policy_sets_one_compute_dtype_on_every_learned_part():
    engine = make_engine(dataclasses.replace(engine_config("tiny"), dtype="float32"))
    policy = build_policy(
        PolicySpec(
            stage="loop",
            backbone=backbone_config("mast", {"hidden": 32, "layers": 1, "heads": 2}),
            model=ModelConfig(
                context="command", feedback=FeedbackConfig(rest=""), reader=ReaderConfig(anchors=8)
            ),
            compute_dtype="bfloat16",
        ),
        obs_dim=5,
        engine=engine,
        programs=[engine.prompt_ids("go east")],
        rows={-1: [0]},
    )
    assert {policy.backbone.compute_dtype, policy.reader.compute_dtype,
            policy.feedback.compute_dtype} == {torch.bfloat16}
    f = policy.feedback.adapt(torch.randn(3, 32))
    assert f.dtype == torch.float32 and policy.reader(torch.randn(3, 64)).dtype == torch.float32
    with pytest.raises(ValueError, match="choose one of"):
        build_policy(
            PolicySpec(
                stage="oracle",
                backbone=backbone_config("mlp"),
                model=ModelConfig(feedback=FeedbackConfig(rest=""), reader=ReaderConfig(anchors=0)),
                compute_dtype="half",
            ),
            obs_dim=5,
        )


def test_cpu_flags_name_the_capability():
    flags = precision.cpu_flags()
    assert torch.backends.cpu.get_cpu_capability() in flags


def test_allocator_setting_takes_on_glibc():
    import platform

    from compass_rl.precision import keep_freed_memory

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("mallopt is glibc's")
    assert keep_freed_memory() is True
