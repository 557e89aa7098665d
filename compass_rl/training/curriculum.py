"""The training curriculum: the stage presets of ``recipes/config/preset/`` run in order.

``python recipes/dagger_bc.py`` (``stage=curriculum``, the default) trains every stage of
``curriculum`` into ``out_dir/<stage>``, each started from the one before (the first from
``init_from``), then writes the flown stage's release into ``out_dir/release``::

    out_dir/
        oracle/ reader/ language/ loop/   one run folder per stage (recipes/dagger_bc.py)
        stages.json                       every stage's wall time and phases, and the last
                                          stage's test-flight summary
        release/                          the last stage's weights and manifest (release.py)
        prefix/                           the programs' encoded keys and values, shared by
                                          the LM stages (removed when the last one ends)

Each stage is its own process (``recipes/dagger_bc.py preset=<stage> ...`` with the
curriculum's own overrides), so the memory of one stage is returned before the next. A
stage whose ``metrics.json`` exists is finished and not rerun; one that was killed resumes
from its newest checkpoint (``resume=true``); a finished stage trained with other overrides
is refused, never overwritten. The stages before the last fly no test flights
(``eval.final_duration=0``: their weights are the same either way); giving
``eval.final_duration`` flies every stage's, for ``recipes/compare_runs.py`` stage by stage.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import yaml

from compass_rl.errors import CompassError, ConfigError
from compass_rl.io import write_json_atomic
from compass_rl.log import get_logger

log = get_logger(__name__)

#: Keys the curriculum sets per stage itself; a user's value of them is the curriculum's.
OWN_KEYS = ("stage", "out_dir", "init_from", "resume", "curriculum")
#: The key of the folder where the LM stages keep the programs' encoded keys and values (the
#: curriculum's ``out_dir/prefix`` unless the user names one).
PREFIX_KEY = "traces.prefix_dir"
#: The key of the test flights' length: the stages before the last fly none (0) unless the
#: user gives it; the last stage's are the release's.
TEST_FLIGHTS_KEY = "eval.final_duration"
#: Keys whose value steers no weight: a finished stage run with another value is kept.
UNSTEERING = (PREFIX_KEY, TEST_FLIGHTS_KEY)


def _given(key: str, overrides: list[str]) -> bool:
    return any(o.lstrip("+~").startswith(f"{key}=") for o in overrides)


def stage_args(name: str, *, overrides: list[str], folder: Path, init_from: str | None,
               prefix_dir: Path, last: bool = True) -> list[str]:
    """The recipe's overrides of stage ``name``: its preset, the user's ``overrides``, its
    run folder, the checkpoint it starts from, the shared prefix folder and, for a stage
    before the ``last`` one, no test flights (unless the user's overrides set their length)."""
    shared = [] if _given(PREFIX_KEY, overrides) else [f"{PREFIX_KEY}={prefix_dir}"]
    unflown = [] if last or _given(TEST_FLIGHTS_KEY, overrides) else [f"{TEST_FLIGHTS_KEY}=0"]
    return [f"preset={name}", *overrides, f"out_dir={folder}", *shared, *unflown,
            *([f"init_from={init_from}"] if init_from else [])]


def stage_overrides(task_overrides: list[str]) -> list[str]:
    """The user's overrides that every stage receives (the curriculum's own keys left out).

    Raises:
        ConfigError: ``preset=``, which names one stage.
    """
    passed = []
    for item in task_overrides:
        key = item.lstrip("+~").split("=", 1)[0]
        if key == "preset":
            raise ConfigError(f"{item!r} names one stage: stage=curriculum runs every preset of "
                              "curriculum (drop it, or give stage=<stage> with it for one run)")
        if key not in OWN_KEYS:
            passed.append(item)
    return passed


def check_curriculum(stages, preset_dir: Path) -> list[str]:
    """The curriculum's stage names, each a preset of ``preset_dir``.

    Raises:
        ConfigError: an empty list, a repeated name or one without a preset.
    """
    stages = list(stages or [])
    known = sorted(p.stem for p in Path(preset_dir).glob("*.yaml"))
    unknown = [s for s in stages if s not in known]
    if not stages or unknown or len(set(stages)) != len(stages):
        raise ConfigError(f"curriculum={stages} is invalid: list stage presets in order, each "
                          f"once, from {known}")
    return stages


def run_curriculum(*, script: str, out_dir: Path, stages: list[str], overrides: list[str],
                   init_from: str | None, config_name: str) -> dict:
    """Train every stage of ``stages`` in order (see the module docstring); returns
    ``{stage: summary}`` of their test flights.

    Raises:
        ConfigError: a finished stage that was trained with other overrides.
        CompassError: a stage that failed (its exit status; its output is above it).
    """
    out_dir = Path(out_dir)
    previous, summaries = init_from, {}
    for name in stages:
        folder = out_dir / name
        args = stage_args(name, overrides=overrides, folder=folder, init_from=previous,
                          prefix_dir=out_dir / "prefix", last=name == stages[-1])
        if (folder / "metrics.json").is_file():
            check_finished(folder, args)
            log.info(f"stage {name}: finished in {folder}, not rerun")
        else:
            resume = (folder / "checkpoints" / "last.pt").is_file() or (
                folder / "checkpoints" / "previous.pt").is_file()
            log.info(f"stage {name}: {'resuming' if resume else 'training'} into {folder}")
            cmd = [sys.executable, script, "--config-name", config_name, *args,
                   *(["resume=true"] if resume else [])]
            t0 = time.time()
            done = subprocess.run(cmd)
            if done.returncode != 0:
                raise CompassError(f"stage {name} failed (exit {done.returncode}, after "
                                   f"{time.time() - t0:.0f} s): its output is above; rerun the "
                                   "same command to resume it")
        summaries[name] = read_summary(folder)
        previous = str(folder / "checkpoints" / "last.pt")
    write_json_atomic(out_dir / "stages.json", summaries)
    shutil.rmtree(out_dir / "prefix", ignore_errors=True)  # every stage has read it
    return summaries


def check_finished(folder: Path, args: list[str]) -> None:
    """Refuse a finished stage whose recorded overrides are not ``args``."""
    recorded = folder / ".hydra" / "overrides.yaml"
    before = yaml.safe_load(recorded.read_text()) if recorded.is_file() else None
    # where the encoded programs were kept and how long the test flights flew steer no weight
    steer = lambda items: [a for a in items or [] if a != "resume=true"  # noqa: E731
                           and not any(_given(key, [a]) for key in UNSTEERING)]
    before, args = steer(before), steer(args)
    if before != args:
        changed = sorted(set(before) ^ set(args))
        raise ConfigError(f"{folder} holds a finished stage trained with other overrides "
                          f"({changed}): give another out_dir, or remove that stage folder to "
                          "train it again (nothing was overwritten)")


def read_summary(folder: Path) -> dict:
    """A finished stage's summary: its test flights (none for a stage before the last,
    ``flights`` 0), wall time and phases."""
    return json.loads((folder / "metrics.json").read_text())["summary"]
