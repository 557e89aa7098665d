"""engine.dtype=int8: the frozen LM's linear layers in int8 for the uses without gradients
through it; refused where a gradient must pass; ``auto`` per CPU and per use; accuracy
against float32 (the tiny engine here, the real Gemma 3 270M under the slow marker)."""

import copy
import dataclasses
import logging

import pytest
import torch
from torch import nn

from compass_rl import precision
from compass_rl.language import quantize
from compass_rl.language.corpus import build_corpus
from compass_rl.language.engines import EngineConfig, engine_config, make_engine
from compass_rl.modules.reasoner import LMReasoner
from compass_rl.precision import (INT8_STEP_COSINE, INT8_STEP_REL, resolve_engine_dtype,
                                  without_lm_gradients)


def _bf16_units(monkeypatch, present: bool):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: present)


@pytest.fixture(params=[quantize.QMAX, quantize.QMAX_SATURATING], ids=["8-bit", "7-bit"])
def weight_range(request, monkeypatch):
    """Either weight range :func:`quantize.weight_qmax` picks (7-bit: AVX2 without VNNI),
    whatever this CPU's; 8-bit only where this CPU's int8 matmul is exact over it."""
    if request.param > quantize.weight_qmax():
        pytest.skip("8-bit weights saturate this CPU's int8 matmul (AVX2 without VNNI)")
    monkeypatch.setattr(quantize, "weight_qmax", lambda: request.param)
    return request.param


def _cosine_bound(qmax: float) -> float:
    """The stated tolerance for weights of range ``qmax``."""
    return INT8_STEP_COSINE[8 if qmax == quantize.QMAX else 7]


def _engine(name: str, dtype: str, **changes):
    with without_lm_gradients():
        return make_engine(dataclasses.replace(engine_config(name), dtype=dtype, **changes))


def per_layer_agreement(engines, programs, feedback, index):
    """(cosine per layer, min over robots; the worst error relative to the largest entry)
    of the second engine's states after each layer against the first's, and z's own."""
    states = []
    for engine in engines:
        reasoner = LMReasoner(engine=engine)
        reasoner.set_programs(programs)
        out = {}
        with torch.no_grad():
            layers = quantize.layer_states(
                engine.model.get_decoder(),
                lambda: out.setdefault("z", reasoner.step(feedback, index)))
        states.append((layers, out["z"]))
    (ref_layers, ref_z), (layers, z) = states
    cos = [nn.functional.cosine_similarity(a, b, dim=-1).min().item()
           for a, b in zip(ref_layers, layers)]
    rel = max(((a - b).abs().max() / a.abs().max()).item() for a, b in zip(ref_layers, layers))
    z_cos = nn.functional.cosine_similarity(ref_z, z, dim=-1).min().item()
    return cos, rel, z_cos


def test_int8_is_refused_where_a_gradient_passes_through_the_lm():
    int8 = dataclasses.replace(engine_config("tiny"), dtype="int8")
    with pytest.raises(ValueError, match="set engine.dtype=auto, float32 or bfloat16") as err:
        make_engine(int8)  # outside without_lm_gradients: an engine for training
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="runs on the CPU"):
        resolve_engine_dtype("int8", "cuda", gradients=False)
    with pytest.raises(ValueError, match="choose one of"):
        EngineConfig(name="tiny", kind="tiny", dtype="int4")
    engine = make_engine(int8, gradients=False)
    reasoner = LMReasoner(engine=engine)
    reasoner.set_programs([engine.prompt_ids("go east")])
    feedback = torch.zeros(2, engine.hidden_size, requires_grad=True)
    with pytest.raises(RuntimeError, match="without gradients"):
        reasoner.step(feedback, torch.zeros(2, dtype=torch.long))


def test_auto_chooses_per_cpu_and_per_use(monkeypatch, caplog):
    _bf16_units(monkeypatch, present=False)
    assert resolve_engine_dtype("auto", gradients=True)[0] == "float32"  # training
    assert resolve_engine_dtype("auto", gradients=False)[0] == "int8"  # flights
    assert resolve_engine_dtype("auto", "meta", gradients=False)[0] == "float32"
    assert resolve_engine_dtype("float32", gradients=False)[0] == "float32"  # as set
    with without_lm_gradients():
        assert resolve_engine_dtype("auto")[0] == "int8"
    assert resolve_engine_dtype("auto")[0] == "float32"
    with caplog.at_level(logging.INFO, logger="compass_rl.language.engines"):
        engine = _engine("tiny", "auto")
    assert engine.precision == "int8" and engine.dtype == torch.float32
    line, = [r.getMessage() for r in caplog.records if "engine.dtype" in r.getMessage()]
    assert "engine.dtype=auto -> int8" in line and "no bf16 units" in line
    assert make_engine(engine_config("tiny")).precision == "float32"
    monkeypatch.setattr(precision, "int8_kernel", lambda: None)  # no fast int8 matmul
    assert resolve_engine_dtype("auto", gradients=False)[0] == "float32"
    _bf16_units(monkeypatch, present=True)
    for gradients in (True, False):
        assert resolve_engine_dtype("auto", gradients=gradients)[0] == "bfloat16"


@pytest.mark.skipif(not hasattr(torch.ops.onednn, "qlinear_pointwise"), reason="no oneDNN")
def test_the_onednn_kernel_computes_what_int_mm_does(monkeypatch):
    """AVX2 without VNNI runs oneDNN's u8×s8 matmul on prepacked weights (torch._int_mm is a
    reference loop there): the same layer outputs, also after a copy of the layer."""
    monkeypatch.setattr(quantize, "weight_qmax", lambda: quantize.QMAX_SATURATING)
    gen = torch.Generator().manual_seed(0)
    linear, x = nn.Linear(64, 24), torch.randn(9, 64, generator=gen)
    outputs = {}
    for kernel in (precision.INT_MM, precision.ONEDNN):
        monkeypatch.setattr(precision, "int8_kernel", lambda kernel=kernel: kernel)
        layer = quantize.Int8Linear.from_linear(linear, torch.tensor([3, 40]))
        with torch.no_grad():
            outputs[kernel] = layer(x)
            assert torch.equal(copy.deepcopy(layer)(x), outputs[kernel])
        assert (layer.packed is not None) == (kernel == precision.ONEDNN)
    torch.testing.assert_close(outputs[precision.ONEDNN], outputs[precision.INT_MM])


def test_int8_linear_layers_keep_embeddings_and_norms_float32():
    engine = _engine("tiny", "int8")
    decoder = engine.model.get_decoder()
    layers = [m for m in decoder.layers.modules() if isinstance(m, quantize.Int8Linear)]
    assert len(layers) == 7 * engine.num_layers  # q, k, v, o, gate, up, down
    assert not any(isinstance(m, nn.Linear) for m in decoder.layers.modules())
    assert isinstance(engine.model.get_output_embeddings(), nn.Linear)  # tied to the table
    assert engine.model.get_input_embeddings().weight.dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in engine.model.parameters())
    assert {m.channels.numel() for m in layers} == {quantize.OUTLIER_CHANNELS}


def test_int8_linear_matches_float_and_keeps_outliers_apart():
    gen = torch.Generator().manual_seed(0)
    linear = nn.Linear(256, 96)
    x = torch.randn(40, 256, generator=gen)
    x[:, 7] *= 40  # one outlier channel, as LM hidden states have
    want = linear(x).detach()
    alone = quantize.Int8Linear.from_linear(linear, torch.tensor([], dtype=torch.long))
    apart = quantize.Int8Linear.from_linear(linear, torch.tensor([7]))
    with torch.no_grad():
        errors = [((layer(x) - want).abs().max() / want.abs().max()).item()
                  for layer in (alone, apart)]
        assert torch.allclose(apart(x[:3]), apart(x)[:3], atol=1e-5)  # rows are independent
    assert errors[1] < 0.02 and errors[1] < errors[0] / 3


def test_the_weight_range_is_the_one_this_cpu_multiplies_exactly():
    assert quantize.weight_qmax() in (quantize.QMAX, quantize.QMAX_SATURATING)
    bound = int(quantize.weight_qmax())
    a = torch.full((17, 64), 127, dtype=torch.int8)
    b = torch.full((64, 8), bound, dtype=torch.int8)
    assert (quantize.int_matmul(a, b) == 127 * bound * 64).all()
    layer = quantize.Int8Linear.from_linear(nn.Linear(32, 8), torch.tensor([], dtype=torch.long))
    assert layer.weight_int8.abs().max() == bound


def test_tiny_int8_states_agree_with_float32_layer_by_layer(weight_range):
    engines = [_engine("tiny", "float32"), _engine("tiny", "int8")]
    programs = [engines[0].prompt_ids(t) for t in ("go east", "the opposite of South", "stop")]
    gen = torch.Generator().manual_seed(0)
    feedback = torch.randn(300, engines[0].hidden_size, generator=gen) * 0.1
    index = torch.arange(300) % 3  # 600 token rows: the compiled int8 blocks
    cos, rel, z_cos = per_layer_agreement(engines, programs, feedback, index)
    assert len(cos) == engines[0].ell
    bound = _cosine_bound(weight_range)
    assert min(cos) >= bound and z_cos >= bound and rel <= INT8_STEP_REL
    # the cached int8 step equals the int8 full program: every row is quantised on its own
    reasoner = LMReasoner(engine=engines[1])
    reasoner.set_programs(programs)
    with torch.no_grad():
        z = reasoner.step(feedback[:5], index[:5])
        full = reasoner.full_forward(feedback[:5], [programs[i] for i in index[:5]])
    assert (z - full).abs().max() <= 1e-4 * full.abs().max()


#: Real engines and their layers (z is read after the last).
REAL_ENGINES = {"gemma3-270m": 18, "smollm2": 30}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(REAL_ENGINES))
def test_real_int8_states_agree_with_float32_layer_by_layer(name, weight_range):
    """The real engines on 42 test prompts of the seven classes under the demo's cue and
    rest token, with 8-bit and with 7-bit weights. Measured against float32: Gemma 3 270M
    z's cosine 0.9945 / 0.9907, per layer at least 0.9921 / 0.9882, largest error 13.9 % /
    18.0 % of the largest entry; SmolLM2 0.9919 / 0.9833, 0.9919 / 0.9620, 7.8 % / 16.3 %."""
    engines = [_engine(name, "float32"), _engine(name, "int8")]
    corpus = build_corpus(0)
    prompts = [p for k in ("plain", "abbreviation", "opposite", "map", "clock", "numeric", "hold")
               for p in corpus.select(split="test", klass=k)[:6]]
    cue = engines[0].tokenizer("The fleet should fly", add_special_tokens=False)["input_ids"]
    programs = [engines[0].prompt_ids(p.text) + cue for p in prompts]
    rest = engines[0].token_embedding(".").expand(len(prompts), -1)
    cos, rel, z_cos = per_layer_agreement(engines, programs, rest, torch.arange(len(prompts)))
    print(f"{name} int8 vs float32: z cosine {z_cos:.4f}, per layer "
          + " ".join(f"{c:.4f}" for c in cos) + f", max rel error {rel:.3f}")
    assert len(cos) == REAL_ENGINES[name]
    bound = _cosine_bound(weight_range)
    assert min(cos) >= bound and z_cos >= bound and rel <= INT8_STEP_REL
