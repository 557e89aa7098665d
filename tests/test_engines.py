"""Reasoning engines: registry, config yamls, frozen LMs, bad input."""

import dataclasses
import re
from pathlib import Path

import pytest
import torch
import yaml

from compass_rl.language.engines import (ENGINES, EngineConfig, engine_config, looks_like_local_path,
                                make_engine)

ROOT = Path(__file__).resolve().parents[1]
ENGINE_YAMLS = ROOT / "recipes" / "config" / "engine"
#: Every registered engine that needs no hub; GGUF engines dequantise on first use (~25 s): slow.
OFFLINE = [pytest.param(name, marks=[pytest.mark.slow] if config.kind == "gguf" else [])
           for name, config in ENGINES.items() if config.kind != "pretrained"]


@pytest.fixture(scope="session")
def engines():
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = make_engine(engine_config(name))
        return cache[name]

    return get


@pytest.mark.parametrize("name", OFFLINE)
def test_offline_engine_is_frozen_and_reads_at_ell(engines, name):
    engine = engines(name)
    assert not engine.model.training
    assert not any(p.requires_grad for p in engine.model.parameters())
    assert 1 <= engine.ell <= engine.num_layers
    ids = engine.prompt_ids("go east")
    assert engine.tokenizer.decode(ids).count("go east") == 1
    # The decoder view runs exactly ell layers and shares the LM's weights.
    decoder = engine.decoder()
    assert decoder.config.num_hidden_layers == engine.ell
    assert engine.model.config.num_hidden_layers == engine.num_layers
    assert decoder.embed_tokens.weight.data_ptr() == engine.model.get_input_embeddings().weight.data_ptr()


def test_registry_covers_the_issue_engines():
    assert {"tiny", "smollm2", "gemma3-270m", "qwen3-0.6b", "qwen3-1.7b", "qwen3-4b"} <= set(ENGINES)
    assert ENGINES["qwen3-1.7b"].ell == 27  # the paper's default readout


@pytest.mark.parametrize("path", sorted(ENGINE_YAMLS.glob("*.yaml")), ids=lambda p: p.stem)
def test_engine_yaml_builds_its_registered_config(path):
    # the keys the engine reads (the defaults list names the group's typed schema)
    mapping = {k: v for k, v in yaml.safe_load(path.read_text()).items() if k != "defaults"}
    assert mapping["name"] == path.stem
    if path.stem == "hf":  # any hub id or folder: source must be given
        with pytest.raises(ValueError, match="engine.source="):
            EngineConfig(**mapping)
        return
    assert EngineConfig(**mapping) == ENGINES[path.stem]


def test_ell_sweep_changes_the_depth_only():
    shallow = make_engine(dataclasses.replace(engine_config("tiny"), ell=2))
    assert shallow.ell == 2 and shallow.num_layers == 4
    assert shallow.decoder().config.num_hidden_layers == 2


def test_tiny_engine_is_deterministic():
    a, b = (make_engine(engine_config("tiny")) for _ in range(2))
    assert torch.equal(a.model.get_input_embeddings().weight, b.model.get_input_embeddings().weight)


@pytest.mark.parametrize("change, message", [
    ({"ell": 9}, r"outside \[1, 4\]"),
    ({"ell": 0}, "must be >= 1"),
    ({"dtype": "float8"}, "dtype"),
    ({"kind": "onnx"}, "kind"),
])
def test_bad_engine_config(change, message):
    with pytest.raises(ValueError, match=message):
        make_engine(dataclasses.replace(engine_config("tiny"), **change))


def test_unknown_engine_lists_registered():
    with pytest.raises(ValueError, match="qwen3-1.7b.*smollm2.*tiny"):
        engine_config("llama-70b")


def test_missing_hub_engine_says_how_to_use_a_local_folder():
    config = dataclasses.replace(engine_config("qwen3-1.7b"), local_files_only=True)
    with pytest.raises(OSError, match="engine.source=DIR"):
        make_engine(config)


@pytest.mark.parametrize("source", ["/nonexistent", "./models/qwen", "../qwen", "~/no/such/model",
                                    "models/qwen/v2"])
def test_missing_local_folder_says_there_is_no_folder(source):
    config = EngineConfig(name="hf", kind="pretrained", source=source)
    with pytest.raises(FileNotFoundError, match=f"no model folder at {re.escape(source)}: set "
                                                "engine.source to a folder") as err:
        make_engine(config)
    assert f"hf download {source}" not in str(err.value) and "\n" not in str(err.value)


def test_hub_ids_are_not_local_paths():
    assert not any(looks_like_local_path(c.source) for c in ENGINES.values()
                   if c.kind == "pretrained")
    assert not looks_like_local_path("HuggingFaceTB/SmolLM2-135M-Instruct")
    assert looks_like_local_path("/abs/Qwen3") and looks_like_local_path("a/b/c")


def test_empty_and_over_context_prompts_are_rejected():
    engine = make_engine(dataclasses.replace(engine_config("tiny"), max_context=64))
    with pytest.raises(ValueError, match="prompt is empty"):
        engine.prompt_ids("   ")
    with pytest.raises(ValueError, match=r"over the context of engine 'tiny' \(64 tokens"):
        engine.prompt_ids("go east")


def test_local_folder_loads_as_a_pretrained_engine(tmp_path, engines):
    tiny = engines("tiny")
    tiny.model.save_pretrained(tmp_path)
    tiny.tokenizer.save_pretrained(tmp_path)
    engine = make_engine(EngineConfig(name="local", kind="pretrained", source=str(tmp_path),
                                      local_files_only=True))
    ids = torch.tensor([tiny.prompt_ids("go east")])
    assert torch.allclose(engine.model(ids).logits, tiny.model(ids).logits, atol=1e-5)


def test_assemble_needs_a_gguf_engine():
    with pytest.raises(ValueError, match="engine.assemble=true needs kind=gguf"):
        EngineConfig(name="x", kind="pretrained", source="a/b", assemble=True)


def test_missing_gguf_package_says_how_to_install_it(tmp_path):
    config = dataclasses.replace(engine_config("gemma3-270m"), source="no_such_gguf_package",
                                 cache_dir=str(tmp_path))
    with pytest.raises(FileNotFoundError, match="make install.*no-such-gguf-package"):
        make_engine(config)


def test_a_failed_assembly_leaves_no_gguf_behind(tmp_path, monkeypatch):
    """A package whose assemble() dies half-way: nothing is left under the final name, so the
    next run assembles again instead of reading a truncated file."""
    package = tmp_path / "pkg" / "broken_gguf_chunks"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text(
        "def assemble(output_path, overwrite=False):\n"
        "    open(output_path, 'wb').write(b'GGUF' * 100)\n"
        "    raise ValueError('Assembled file sha256 did not match expected value')\n")
    monkeypatch.syspath_prepend(str(tmp_path / "pkg"))
    config = EngineConfig(name="broken", kind="gguf", source="broken_gguf_chunks",
                          gguf_file="m.gguf", assemble=True, cache_dir=str(tmp_path / "cache"))
    with pytest.raises(ValueError, match="sha256"):
        make_engine(config)
    assert list((tmp_path / "cache" / "gguf").iterdir()) == []


def test_option_scores_are_the_log_probability_of_each_reply():
    """The batched, right-aligned scoring equals each reply's log-probability from its own
    unpadded forward pass, and differs between commands."""
    from compass_rl.evaluation.engine_table import option_scores

    # float32 whatever the CPU: the claim is the alignment, not bf16 rounding
    engine = make_engine(dataclasses.replace(engine_config("tiny"), dtype="float32"))
    options = ["North", "Southeast", "Stop"]
    scores = option_scores(engine, ["go east", "stop."], options, prefix="Answer:")
    after = engine.tokenizer("Answer:", add_special_tokens=False)["input_ids"]
    for i, text in enumerate(["go east", "stop."]):
        base = engine.prompt_ids(text) + after
        for k, option in enumerate(options):
            reply = engine.tokenizer(" " + option, add_special_tokens=False)["input_ids"]
            with torch.no_grad():
                logp = engine.model(input_ids=torch.tensor([base + reply])).logits[0].float()
            logp = logp.log_softmax(-1)
            want = sum(logp[len(base) - 1 + j, t] for j, t in enumerate(reply))
            assert scores[i, k] == pytest.approx(float(want), abs=1e-4)
    assert not torch.allclose(scores[0], scores[1])
