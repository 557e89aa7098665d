"""Integration on the real embedded engines, SmolLM2-135M-Instruct and Gemma 3 270M (slow:
CI runs it). The engine tests run on every real engine; the bf16 z measurement on SmolLM2."""

import dataclasses

import pytest
import torch

from compass_rl.language.engines import engine_config, make_engine
from compass_rl.modules.reasoner import LMReasoner, unique_programs
from compass_rl.precision import native_bf16
from compass_rl.language.traces import SamplingConfig, TraceStore, generate_traces, programs_for

pytestmark = pytest.mark.slow

#: The bf16 measurements on hundreds of token rows need a CPU that multiplies bf16 natively:
#: one that emulates it runs them about 50x slower than float32 (and flies float32 there).
native_bf16_only = pytest.mark.skipif(
    not native_bf16("cpu"), reason="this CPU emulates bfloat16 (no AMX or AVX512-BF16), so "
    "`auto` is float32 here; the bf16 cached-step tolerance is still tested")

#: Real engines and what each must be: (layers L, width d_LM, parameter range).
REAL_ENGINES = {
    "smollm2": (30, 576, (134e6, 136e6)),
    "gemma3-270m": (18, 640, (267e6, 269e6)),
}


@pytest.fixture(scope="module", params=sorted(REAL_ENGINES))
def real(request):
    """A float32 reference engine (the bf16 tests build their own)."""
    return make_engine(dataclasses.replace(engine_config(request.param), dtype="float32"))


@pytest.fixture(scope="module")
def smollm2():
    return make_engine(dataclasses.replace(engine_config("smollm2"), dtype="float32"))


def test_real_engine_is_the_real_model(real):
    layers, width, (low, high) = REAL_ENGINES[real.config.name]
    assert (real.num_layers, real.hidden_size, real.ell) == (layers, width, layers)
    n_params = sum(p.numel() for p in real.model.parameters())
    assert low < n_params < high
    text = real.tokenizer.decode(real.prompt_ids("go east"))
    assert "Options: North, Northeast" in text and text.count("go east") == 1
    if real.config.name == "smollm2":  # an instruct model: the prompt is a user turn
        assert "<|im_start|>assistant" in text
    # the scale learned tokens start at is the scale the first layer reads
    ids = torch.arange(0, 2000, 7, device=real.device)
    assert real.embed(ids).norm(dim=-1).mean().item() == pytest.approx(real.embedding_norm(),
                                                                        rel=0.25)


def test_real_traces_feed_the_reasoner_and_the_cache_matches_the_full_program(real, tmp_path):
    store = TraceStore(tmp_path, engine=real.identity)
    sampling = SamplingConfig(max_new_tokens=48)
    stats = generate_traces(real, store, ["go east", "stop"], k=3, sampling=sampling,
                            progress=False)
    assert stats["sampled"] == 6
    traces = store.get(store.key("go east", rose=8, sampling=sampling, seed=0))
    assert all(text.strip() for text in traces.texts)  # the LM wrote something
    programs = programs_for(real, traces) + programs_for(
        real, store.get(store.key("stop", rose=8, sampling=sampling, seed=0)))
    unique, index = unique_programs(programs + programs[:2])
    reasoner = LMReasoner(engine=real)
    reasoner.set_programs(unique)
    f = torch.randn(len(index), real.hidden_size, generator=torch.Generator().manual_seed(0))
    f = (f * 0.1).requires_grad_(True)
    z = reasoner.step(f, index)
    reference = reasoner.full_forward(f.detach(), [unique[i] for i in index])
    # float32 sums over every layer in another order: agreement to 1e-4 of the largest entry
    assert (z - reference).abs().max().item() < 1e-4 * reference.abs().max().item()
    z.square().mean().backward()
    assert reasoner.goal.grad.abs().sum() > 0 and f.grad.abs().sum() > 0
    assert all(p.grad is None for p in real.model.parameters())
    # f held at rest: its keys kept per program, g alone through the LM
    rest = f[0].detach()
    kept = reasoner.step_at_rest(rest, index)
    reference = reasoner.full_forward(rest.expand(len(index), -1), [unique[i] for i in index])
    assert (kept - reference).abs().max().item() < 1e-4 * reference.abs().max().item()


@native_bf16_only
def test_bf16_reasoning_state_against_fp32(smollm2):
    """z of SmolLM2 in bfloat16 (weights, prefix cache and step) against float32, on test
    prompts of the seven training classes under the demo's cue and rest token. Measured:
    raw cosine >= 0.998; after standardisation with the float32 corpus statistics the
    per-robot cosine has median 0.97 (min 0.78) and the worst dimension is off by ~2 std,
    while a reader trained on either reads the test split equally well (0.80° / 0.81°)."""
    from compass_rl.language.corpus import build_corpus

    corpus = build_corpus(0)
    prompts = [p for k in ("plain", "abbreviation", "opposite", "map", "clock", "numeric", "hold")
               for p in corpus.select(split="test", klass=k)[:6]]
    low = make_engine(dataclasses.replace(engine_config("smollm2"), dtype="bfloat16"))
    states = {}
    for engine in (smollm2, low):
        cue = engine.tokenizer("The fleet should fly", add_special_tokens=False)["input_ids"]
        reasoner = LMReasoner(engine=engine)
        reasoner.set_programs([engine.prompt_ids(p.text) + cue for p in prompts])
        rest = engine.token_embedding(".").expand(len(prompts), -1)
        with torch.no_grad():
            states[engine.dtype] = reasoner.step(rest, torch.arange(len(prompts)))
    ref, z = states[torch.float32], states[torch.bfloat16]
    assert torch.nn.functional.cosine_similarity(ref, z, dim=-1).min() > 0.995
    mean, std = ref.mean(0), ref.std(0).clamp_min(1e-3)
    cos = torch.nn.functional.cosine_similarity((ref - mean) / std, (z - mean) / std, dim=-1)
    assert cos.median() > 0.95
    assert ((ref - z) / std).abs().max() < 4.0


@pytest.mark.parametrize("name", sorted(REAL_ENGINES))
def test_bf16_cached_step_matches_the_full_program(name):
    from compass_rl.precision import BF16_STEP_COSINE, BF16_STEP_REL

    low = make_engine(dataclasses.replace(engine_config(name), dtype="bfloat16"))
    programs = [low.prompt_ids(t) for t in ("go east", "the opposite of South", "stop")]
    reasoner = LMReasoner(engine=low)
    reasoner.set_programs(programs)
    index = torch.tensor([0, 0, 1, 2, 2, 2])
    f = torch.randn(len(index), low.hidden_size,
                    generator=torch.Generator().manual_seed(0)) * 0.1
    with torch.no_grad():
        z = reasoner.step(f, index)
        ref = reasoner.full_forward(f, [programs[i] for i in index])
    assert torch.nn.functional.cosine_similarity(z, ref, dim=-1).min() >= BF16_STEP_COSINE
    assert (z - ref).abs().max() <= BF16_STEP_REL * ref.abs().max()


@native_bf16_only
@pytest.mark.parametrize("name", sorted(REAL_ENGINES))
def test_compiled_bf16_step_is_as_close_to_float32_as_the_eager_one(name):
    """The compiled RMSNorms and MLPs (a 512-row step) against transformers' eager forwards,
    both in bf16, each against the eager float32 step. Measured at 1024 robots: cosine to
    float32 median 0.99979 (compiled) / 0.99976 (eager) on SmolLM2, 0.99981 / 0.99981 on
    Gemma 3 270M."""
    from compass_rl.language import lm_kernels

    states = {}
    for dtype, kernels in (("float32", "eager"), ("bfloat16", "eager"),
                           ("bfloat16", "compiled")):
        engine = make_engine(dataclasses.replace(engine_config(name), dtype=dtype,
                                                 kernels=kernels))
        reasoner = LMReasoner(engine=engine)
        reasoner.set_programs([engine.prompt_ids(t) for t in ("go east", "stop", "head north")])
        robots = lm_kernels.MIN_ROWS // 2
        f = torch.randn(robots, engine.hidden_size,
                        generator=torch.Generator().manual_seed(0)) * 0.5
        with torch.no_grad():
            states[dtype, kernels] = reasoner.step(f, torch.arange(robots) % 3)
    ref = states["float32", "eager"]
    cos = {k: torch.nn.functional.cosine_similarity(z, ref, dim=-1) for k, z in states.items()}
    eager, compiled = cos["bfloat16", "eager"], cos["bfloat16", "compiled"]
    assert compiled.median() >= eager.median() - 1e-4
    assert compiled.min() >= eager.min() - 0.01
