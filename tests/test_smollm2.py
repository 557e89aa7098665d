"""Integration on the real embedded engine, SmolLM2-135M-Instruct (slow: CI runs it)."""

import pytest
import torch

from compass_rl.engines import engine_config, make_engine
from compass_rl.modules.reasoner import LMReasoner, unique_programs
from compass_rl.traces import SamplingConfig, TraceStore, generate_traces, programs_for

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def smollm2():
    return make_engine(engine_config("smollm2"))


def test_smollm2_is_the_real_model(smollm2):
    assert (smollm2.num_layers, smollm2.hidden_size, smollm2.ell) == (30, 576, 30)
    n_params = sum(p.numel() for p in smollm2.model.parameters())
    assert 134e6 < n_params < 136e6
    reply = smollm2.tokenizer.decode(smollm2.prompt_ids("go east"))
    assert "<|im_start|>assistant" in reply and "Options: North, Northeast" in reply


def test_real_traces_feed_the_reasoner_and_the_cache_matches_the_full_program(smollm2, tmp_path):
    store = TraceStore(tmp_path, engine=smollm2.identity)
    sampling = SamplingConfig(max_new_tokens=48)
    stats = generate_traces(smollm2, store, ["go east", "stop"], k=3, sampling=sampling,
                            progress=False)
    assert stats["sampled"] == 6
    traces = store.get(store.key("go east", rose=8, sampling=sampling, seed=0))
    assert all(text.strip() for text in traces.texts)  # the LM wrote something
    programs = programs_for(smollm2, traces) + programs_for(
        smollm2, store.get(store.key("stop", rose=8, sampling=sampling, seed=0)))
    unique, index = unique_programs(programs + programs[:2])
    reasoner = LMReasoner(engine=smollm2)
    reasoner.set_programs(unique)
    f = (torch.randn(len(index), 576, generator=torch.Generator().manual_seed(0)) * 0.1)
    f.requires_grad_(True)
    z = reasoner.step(f, index)
    reference = reasoner.full_forward(f.detach(), [unique[i] for i in index])
    assert (z - reference).abs().max().item() < 1e-4
    z.square().mean().backward()
    assert reasoner.goal.grad.abs().sum() > 0 and f.grad.abs().sum() > 0
    assert all(p.grad is None for p in smollm2.model.parameters())
