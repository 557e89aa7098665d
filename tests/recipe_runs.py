"""Helpers for tests that run the recipes: a small, short dagger_bc run on the tiny engine."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"hidden": 32, "layers": 2}


def small_settings(name):
    return {**SMALL, **({"heads": 2} if name == "mast" else {})}


#: One run of the base settings (``stage=curriculum``, the recipe's default, runs every preset).
ONE_RUN = "stage=language"


def recipe_args(out_dir, traces_dir, *extra):
    """A short tiny-engine run of ``stage=language`` unless ``extra`` names another stage."""
    return [sys.executable, "recipes/dagger_bc.py", "engine=tiny", ONE_RUN, f"out_dir={out_dir}",
            f"traces.dir={traces_dir}", "train.updates_per_epoch=3", "eval.every=1",
            "eval.duration=2", "eval.final_duration=2", "eval.n_agents=16", "env.fleets=2",
            "env.team_sizes=[8,16]", "env.episode_seconds=3", "backbone.hidden=32",
            "backbone.layers=2", "data.prompts_per_class=2", "data.val_prompts_per_class=1",
            "data.test_prompts_per_class=1", "traces.k=2", "traces.sampling.max_new_tokens=8",
            "buffer.batch_slices=2", "pretrain.steps=5", "pretrain.fold_steps=100",
            "progress=false",
            "logger.backend=csv", *extra]


def run(args, timeout=600):
    return subprocess.run(args, capture_output=True, text=True, cwd=ROOT, timeout=timeout)
