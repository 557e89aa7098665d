"""The engine's own ceiling (compass_rl.evaluation.engine_ceiling): the zero-shot test
classes asked directly, their examples never drawn from them."""

import dataclasses

import numpy as np
import pytest
import torch

from compass_rl.evaluation import engine_ceiling as ec
from compass_rl.language.corpus import build_corpus
from compass_rl.language.engines import engine_config, make_engine


@pytest.fixture(scope="module")
def tiny():
    return make_engine(dataclasses.replace(engine_config("tiny"), dtype="float32"))


def test_the_test_sets_are_the_zero_shot_classes_and_the_examples_training_prompts():
    corpus = build_corpus(0)
    sets = ec.test_sets(corpus, numeric=10, seed=0)
    assert {p.klass for p in sets["concept"]} == {"vague"} and len(sets["concept"]) == 48
    assert {p.klass for p in sets["secondary"]} == {"secondary"} and len(sets["secondary"]) == 24
    assert len(sets["numeric"]) == 10 and all(p.split == "test" for s in sets.values() for p in s)
    shots = ec.shot_examples(corpus, 5, rose=8, seed=0)
    texts = [line.removeprefix("Command: ") for line in shots.splitlines()[::2]]
    train = {p.text: p for k in ec.SHOT_CLASSES for p in corpus.select(split="train", klass=k)}
    assert len(texts) == 5 and all(t in train for t in texts)
    assert len({train[t].heading for t in texts}) == 5  # five different headings


def test_an_answer_is_the_option_scored_most_likely(tiny):
    """rose_scores is each option's summed log-probability after the context: the argmax is
    the option a full forward of context + option scores highest."""
    context = tiny.tokenizer("Command: go east\nDirection:")["input_ids"]
    options = ["North", "East", "South-southwest"]
    scores = ec.rose_scores(tiny, [context], options)[0]
    for k, option in enumerate(options):
        reply = tiny.tokenizer(" " + option, add_special_tokens=False)["input_ids"]
        ids = torch.tensor([context + reply])
        with torch.no_grad():
            logp = tiny.model(input_ids=ids).logits.float().log_softmax(-1)[0]
        want = sum(logp[len(context) - 1 + j, t] for j, t in enumerate(reply))
        torch.testing.assert_close(scores[k], want, atol=1e-4, rtol=1e-4)


def test_the_ceiling_reports_every_set_and_way_of_asking(tiny):
    rows = ec.engine_ceiling(tiny, build_corpus(0), shots=2, numeric=3)
    assert [(r["set"], r["mode"]) for r in rows] == [
        ("concept", "zero-shot"), ("concept", "2-shot"), ("secondary", "zero-shot"),
        ("secondary", "2-shot"), ("numeric", "zero-shot"), ("numeric", "2-shot"),
        ("numeric", "2-shot, bearing written")]
    for r in rows:
        assert 0 <= r["exact"] <= 1 and 0 <= r["median_error_deg"] <= 180
    assert 0 <= rows[0]["cardinal_exact"] <= 1


def test_an_answer_within_half_a_sector_is_exact():
    answers = ec.Answers(truth=np.array([0.0, 90.0, 350.0]), answered=np.array([10.0, 135.0, 0.0]))
    assert answers.summary(45.0) == {"prompts": 3, "median_error_deg": 10.0, "exact": 2 / 3}


def test_the_benchmark_prints_a_row_per_set_and_way_of_asking():
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, str(root / "benchmarks" / "engine_ceiling.py"),
                           "--engines", "tiny", "--shots", "2", "--numeric", "3"],
                          capture_output=True, text=True, cwd=root, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| tiny | ")]
    assert len(rows) == 7 and "| concept | zero-shot | 48 |" in rows[0]
    assert proc.stdout.strip().splitlines()[-1].startswith(
        "engine_ceiling_tiny_numeric_2shot_bearing_written_median_deg=")
