"""The engine's own ceiling: what the frozen LM answers, with no training at all, when asked
directly for the direction of the zero-shot test commands.

Three test sets of the corpus's test split, none of them ever trained or validated on:
``concept`` (one prompt per concept phrasing, 8-point rose), ``secondary`` (one per
secondary-intercardinal phrasing, 16-point rose) and ``numeric`` (a seeded draw of bearings
written in digits). Two ways of asking:

* **zero-shot**: ``A fleet of robots is told: "<command>". The compass direction the fleet
  should fly is`` and the rose word the engine scores most likely next;
* **few-shot**: ``shots`` examples ``Command: <command>\\nDirection: <rose word>`` drawn from
  training prompts of the training classes (never a concept or secondary one), then the
  command, and again the rose word scored most likely.

For Numeric the engine also writes the bearing itself (few-shot ``Bearing: <digits>``
examples, greedy, a few tokens): how well it could copy the number a rose word cannot hold.
A prompt's error is the angle between its heading and the answer's; "exact" is an answer
within half a rose sector (22.5° on the 8-point rose, 11.25° on the 16-point one).
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass

import numpy as np
import torch

from compass_rl.language.corpus import ROSE8, ROSE8_HEADINGS, ROSE16, Corpus
from compass_rl.language.headings import heading_error

ROSE16_HEADINGS = {name: 22.5 * k for k, name in enumerate(ROSE16)}
#: The zero-shot question (the command is put between the quotes).
ZERO_SHOT = 'A fleet of robots is told: "{command}". The compass direction the fleet should fly is'
#: The training classes few-shot examples are drawn from (moving ones with a rose word).
SHOT_CLASSES = ("plain", "abbreviation", "opposite", "map", "clock")
SETS = {"concept": ("vague", 8), "secondary": ("secondary", 16), "numeric": ("numeric", 8)}


@dataclass(frozen=True)
class Answers:
    """One test set asked one way: each prompt's heading, the heading answered and its error."""

    truth: np.ndarray
    answered: np.ndarray

    @property
    def errors(self) -> np.ndarray:
        return heading_error(self.answered, self.truth)

    def summary(self, sector: float) -> dict:
        err = self.errors
        return {"prompts": len(err), "median_error_deg": float(np.median(err)),
                "exact": float((err < sector / 2).mean())}


def test_sets(corpus: Corpus, *, numeric: int, seed: int) -> dict[str, list]:
    """The probe's prompts: one test prompt per concept and per secondary phrasing (its
    first template), and ``numeric`` Numeric test prompts (seeded)."""
    out = {}
    for name, (klass, _) in SETS.items():
        prompts = corpus.select(split="test", klass=klass)
        if name == "numeric":
            out[name] = random.Random(seed).sample(prompts, min(numeric, len(prompts)))
        else:
            first = {}
            for p in prompts:
                first.setdefault(p.surface, p)
            out[name] = list(first.values())
    return out


def shot_examples(corpus: Corpus, shots: int, *, rose: int, seed: int) -> str:
    """``shots`` ``Command: … / Direction: …`` examples from training prompts of the
    training classes, each with a different heading (seeded)."""
    pool = [p for k in SHOT_CLASSES for p in corpus.select(split="train", klass=k)]
    random.Random(seed).shuffle(pool)
    names = dict(zip(ROSE8_HEADINGS.values(), ROSE8_HEADINGS))
    picked, seen = [], set()
    for p in pool:
        if p.heading not in seen:
            seen.add(p.heading)
            picked.append(f"Command: {p.text}\nDirection: {names[p.heading]}\n")
        if len(picked) == shots:
            break
    return "".join(picked)


def rose_scores(engine, contexts: list[list[int]], options: list[str]) -> torch.Tensor:
    """``[P, K]`` log-probability of each option (its tokens summed, after a space) as the
    continuation of each context's token ids: the context runs once, its keys and values
    are repeated for the options, which then run together."""
    replies = [engine.tokenizer(" " + o, add_special_tokens=False)["input_ids"] for o in options]
    width = max(map(len, replies))
    pad = engine.tokenizer.pad_token_id
    after = torch.tensor([r + [pad] * (width - len(r)) for r in replies], device=engine.device)
    out = torch.empty(len(contexts), len(options))
    for i, base in enumerate(contexts):
        n = len(base)
        with torch.no_grad():
            head = engine.model(input_ids=torch.tensor([base], device=engine.device),
                                use_cache=True, logits_to_keep=1)
            first = head.logits[0, -1].float().log_softmax(-1)  # predicts each reply's first token
            cache = head.past_key_values
            cache.batch_repeat_interleave(len(options))
            positions = torch.arange(n, n + width, device=engine.device).expand(len(options), -1)
            rest = engine.model(input_ids=after, cache=cache, position_ids=positions,
                                attention_mask=torch.ones(len(options), n + width, dtype=torch.long,
                                                          device=engine.device)
                                ).logits.float().log_softmax(-1)
        for k, r in enumerate(replies):
            out[i, k] = first[r[0]] + sum(rest[k, j - 1, r[j]] for j in range(1, len(r)))
    return out


def ask_rose(engine, prompts, *, rose: int, prefix: str, template: str) -> Answers:
    """The rose word the engine scores most likely after ``prefix`` + ``template`` of each
    prompt's command."""
    headings = ROSE8_HEADINGS if rose == 8 else ROSE16_HEADINGS
    options = list(headings)
    contexts = [engine.tokenizer(prefix + template.format(command=p.text))["input_ids"]
                for p in prompts]
    best = rose_scores(engine, contexts, options).argmax(-1)
    return Answers(truth=np.array([p.heading for p in prompts]),
                   answered=np.array([headings[options[k]] for k in best.tolist()]))


def ask_bearing(engine, prompts, shots: list, *, max_new_tokens: int = 8) -> Answers:
    """The bearing the engine writes after few-shot ``Bearing:`` examples (greedy); an
    answer without a number counts as 180° off."""
    prefix = "".join(f"Command: {p.text}\nBearing: {p.heading:g}\n" for p in shots)
    answered = []
    for p in prompts:
        ids = engine.tokenizer(prefix + f"Command: {p.text}\nBearing:",
                               return_tensors="pt")["input_ids"].to(engine.device)
        with torch.no_grad():
            out = engine.model.generate(ids, max_new_tokens=max_new_tokens, do_sample=False,
                                        pad_token_id=engine.tokenizer.pad_token_id)
        text = engine.tokenizer.decode(out[0, ids.shape[1]:], skip_special_tokens=True)
        number = re.match(r"\s*(-?\d+(?:\.\d+)?)", text)
        answered.append(float(number.group(1)) if number else p.heading + 180.0)
    return Answers(truth=np.array([p.heading for p in prompts]), answered=np.array(answered))


def engine_ceiling(engine, corpus: Corpus, *, shots: int = 5, numeric: int = 64,
                   seed: int = 0) -> list[dict]:
    """One row per test set and way of asking: ``set``, ``mode``, ``prompts``,
    ``median_error_deg``, ``exact`` (and ``cardinal_exact`` for concepts)."""
    rows = []
    for name, prompts in test_sets(corpus, numeric=numeric, seed=seed).items():
        rose = SETS[name][1]
        sector = 360.0 / rose
        for mode, prefix in (("zero-shot", ""),
                             (f"{shots}-shot", shot_examples(corpus, shots, rose=rose, seed=seed))):
            template = ZERO_SHOT if not prefix else "Command: {command}\nDirection:"
            answers = ask_rose(engine, prompts, rose=rose, prefix=prefix, template=template)
            row = {"set": name, "mode": mode, **answers.summary(sector)}
            if name == "concept":
                cardinal = np.isin(answers.truth, (0.0, 90.0, 180.0, 270.0))
                row["cardinal_exact"] = float((answers.errors[cardinal] < sector / 2).mean())
            rows.append(row)
        if name == "numeric":
            shots_pool = random.Random(seed + 1).sample(
                corpus.select(split="train", klass="numeric"), shots)
            answers = ask_bearing(engine, prompts, shots_pool)
            rows.append({"set": name, "mode": f"{shots}-shot, bearing written",
                         **answers.summary(sector)})
    return rows
