"""The curriculum (``python recipes/dagger_bc.py`` with no stage) and its release: every
preset in order, a killed run resumed at its stage, a finished stage kept, the release's
manifest checked on load."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir

from compass_rl.checkpoint import load_checkpoint
from compass_rl.errors import CheckpointError
from compass_rl.release import MANIFEST, WEIGHTS, verify_release
from compass_rl.training.curriculum import TEST_FLIGHTS_KEY, check_finished, stage_args
from recipe_runs import ONE_RUN, ROOT, recipe_args, run

PRESETS = ROOT / "recipes" / "config" / "preset"
STAGES = ["oracle", "reader", "language", "loop"]


def curriculum_args(out_dir, traces, *extra):
    """The tiny-engine settings of recipe_args, as a curriculum (no stage named) with its own
    test flights (the last stage's alone, 30 s)."""
    return [a for a in recipe_args(out_dir, traces, "checkpoint.every=1", *extra)
            if a != ONE_RUN and not a.startswith(f"{TEST_FLIGHTS_KEY}=")]


@pytest.fixture(scope="module")
def killed_and_resumed(tmp_path_factory):
    """A tiny curriculum killed while its reader stage trains, then run again."""
    tmp = tmp_path_factory.mktemp("curriculum")
    args = curriculum_args(tmp / "run", tmp / "traces", "train.epochs=3")
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    reader = tmp / "run" / "reader" / "checkpoints" / "last.pt"
    deadline = time.time() + 600
    while not reader.is_file() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert reader.is_file() and not (tmp / "run" / "reader" / "metrics.json").exists()
    oracle = (tmp / "run" / "oracle" / "checkpoints" / "last.pt").read_bytes()
    again = run(args)
    return tmp, args, oracle, again


@pytest.mark.slow
def test_a_killed_curriculum_resumes_at_its_stage(killed_and_resumed):
    tmp, _, oracle, again = killed_and_resumed
    assert again.returncode == 0, again.stderr[-3000:]
    assert "stage oracle: finished" in again.stderr and "not rerun" in again.stderr
    assert "stage reader: resuming" in again.stderr and "stage language: training" in again.stderr
    assert (tmp / "run" / "oracle" / "checkpoints" / "last.pt").read_bytes() == oracle
    # the LM stages read the programs' keys and values the first one encoded; then removed
    assert len(re.findall(r"prefix cache: \d+ programs read from .*/run/prefix/", again.stderr)) == 3
    assert not (tmp / "run" / "prefix").exists()
    for stage in STAGES:
        assert load_checkpoint(tmp / "run" / stage / "checkpoints" / "last.pt")["epoch"] == 3
    stages = json.loads((tmp / "run" / "stages.json").read_text())
    assert {name: s["stage"] for name, s in stages.items()} == {
        "oracle": "oracle", "reader": "language", "language": "language", "loop": "loop"}
    # the stages before the last fly no test flights and draw none; the last flies all 7
    assert {name: s["flights"] for name, s in stages.items()} == {
        "oracle": 0, "reader": 0, "language": 0, "loop": 7}
    assert all(s["phases_s"]["test flights"] == 0 for name, s in stages.items() if name != "loop")
    assert [p.parent.name for p in (tmp / "run").glob("*/test_flight.png")] == ["loop"]
    # the last line is the release's test-flight summary; the release verifies
    assert json.loads(again.stdout.strip().splitlines()[-1])["stage"] == "loop"
    assert verify_release(tmp / "run" / "release") == tmp / "run" / "release" / WEIGHTS


@pytest.mark.slow
def test_a_finished_stage_trained_otherwise_is_refused_and_kept(killed_and_resumed):
    tmp, args, _, _ = killed_and_resumed
    before = {p: p.read_bytes() for p in (tmp / "run").rglob("*.json")}
    other = run([*args, "train.lr=5e-4"])
    assert other.returncode == 2
    line = other.stderr.strip().splitlines()[-1]
    assert "holds a finished stage trained with other overrides" in line
    assert "train.lr=5e-4" in line and "nothing was overwritten" in line
    assert {p: p.read_bytes() for p in (tmp / "run").rglob("*.json")} == before


@pytest.mark.slow
def test_a_release_that_does_not_match_its_manifest_is_refused(killed_and_resumed, tmp_path):
    release = killed_and_resumed[0] / "run" / "release"
    manifest = json.loads((release / MANIFEST).read_text())
    assert manifest["engine"]["name"] == "tiny" and manifest["command"].startswith(
        "python recipes/dagger_bc.py engine=tiny")
    assert {"commit", "clean", "hardware", "metrics", "config", "sha256"} <= set(manifest)
    assert set(manifest["wall_s"]) == {*STAGES, "total"} and manifest["metrics"]["stage"] == "loop"
    assert manifest["config"]["stage"] == "loop" and manifest["hardware"]["cores"] >= 1
    cases = {"weights": (lambda d: (d / WEIGHTS).write_bytes((d / WEIGHTS).read_bytes()[:-1] + b"x"),
                         "does not match the SHA-256"),
             "engine": (lambda d: _edit(d, engine={**manifest["engine"], "name": "smollm2"}),
                        "the engine here differs from the one bad-engine was trained with in "
                        "['name']"),
             "manifest": (lambda d: (d / MANIFEST).write_text("{not json"),
                          "is not a release manifest")}
    for name, (spoil, message) in cases.items():
        folder = tmp_path / f"bad-{name}"
        shutil.copytree(release, folder)
        spoil(folder)
        with pytest.raises(CheckpointError, match=re.escape(message)):
            verify_release(folder)
        fly = run([sys.executable, "recipes/fly.py", f"checkpoint={folder}", "n_agents=8",
                   "duration=1", "progress=false", f"out_dir={tmp_path / ('fly-' + name)}"])
        assert fly.returncode == 2 and message in fly.stderr, fly.stderr[-2000:]
        assert len(fly.stderr.strip().splitlines()) == 1
        assert not (tmp_path / f"fly-{name}" / "metrics.json").exists()


def _edit(folder: Path, **changes) -> None:
    path = folder / MANIFEST
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


@pytest.mark.slow
def test_fold_fidelity_reads_the_reader_stage_and_the_zero_shot_classes(killed_and_resumed):
    """benchmarks/fold_fidelity.py on the tiny curriculum's reader stage: the fold's gap on
    the test prompts, then R and S on every concept and secondary-intercardinal test prompt."""
    tmp, _, _, _ = killed_and_resumed
    reader = tmp / "run" / "reader" / "checkpoints" / "last.pt"
    proc = run([sys.executable, "benchmarks/fold_fidelity.py", str(reader), "--steps", "5",
                "20", "--zero-shot", "--zero-shot-prompts", "16"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    assert re.fullmatch(r"fold_zero_shot_concept_median_20_vs_reader=\d+\.\d{3}", lines[-1])
    assert lines[-6].startswith("zero-shot test prompts (16 concept, 16 secondary)")
    cell = r"\d+° / \d+%"
    for steps, line in zip(("5", "20"), lines[-3:-1]):
        assert re.fullmatch(rf"\| {steps} \| {cell} \| {cell} \| [\d.]+° \| {cell} \| {cell} "
                            rf"\| [\d.]+° \|", line), line
    assert any(re.match(r"fold_gap_median_20_vs_5=", line) for line in lines)
    # the loop stage reads z itself: refused in one line
    loop = run([sys.executable, "benchmarks/fold_fidelity.py",
                str(tmp / "run" / "loop" / "checkpoints" / "last.pt")])
    assert loop.returncode != 0 and "model.context=command" in loop.stderr.strip().splitlines()[-1]


def test_the_stages_before_the_last_fly_no_test_flights_unless_their_length_is_given(tmp_path):
    """Their weights are the same either way: a finished stage run with test flights is kept
    by a curriculum that flies none (and the other way round)."""
    common = dict(folder=tmp_path / "reader", init_from="o.pt", prefix_dir=tmp_path / "prefix")
    before = stage_args("reader", overrides=["seed=1"], last=False, **common)
    assert f"{TEST_FLIGHTS_KEY}=0" in before
    assert not any(a.startswith(TEST_FLIGHTS_KEY) for a in
                   stage_args("loop", overrides=["seed=1"], last=True, **common))
    given = stage_args("reader", overrides=[f"{TEST_FLIGHTS_KEY}=10"], last=False, **common)
    assert [a for a in given if a.startswith(TEST_FLIGHTS_KEY)] == [f"{TEST_FLIGHTS_KEY}=10"]
    (tmp_path / "reader" / ".hydra").mkdir(parents=True)
    flown = stage_args("reader", overrides=["seed=1"], last=True, **common)
    (tmp_path / "reader" / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(flown))
    check_finished(tmp_path / "reader", before)  # kept: the test flights steer no weight
    with pytest.raises(Exception, match="trained with other overrides"):
        check_finished(tmp_path / "reader", stage_args("reader", overrides=["seed=2"],
                                                       last=False, **common))


def test_no_argument_is_the_curriculum_of_the_released_configuration():
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose(config_name="dagger_bc")
        assert cfg.stage == "curriculum" and list(cfg.curriculum) == STAGES
        assert cfg.engine.name == "gemma3-270m" and cfg.backbone.name == "mast"
        loop = compose(config_name="dagger_bc", overrides=["preset=loop"])
        assert loop.stage == "loop" and loop.model.context == "latent" and loop.model.goal.deep
        paper = compose(config_name="dagger_bc_paper_g", overrides=["preset=loop"])
        assert paper.stage == "loop" and not paper.model.goal.deep
        swapped = compose(config_name="dagger_bc", overrides=["preset=reader", "engine=smollm2",
                                                              "train.epochs=3"])
        assert swapped.engine.name == "smollm2" and swapped.train.epochs == 3


@pytest.mark.parametrize("stage", STAGES)
def test_every_preset_key_says_what_it_does(stage):
    """One comment line right above every key of a stage preset."""
    lines = (PRESETS / f"{stage}.yaml").read_text().splitlines()
    assert lines[0] == "# @package _global_"
    for i, line in enumerate(lines):
        if line.strip() and not line.lstrip().startswith("#") and not line.rstrip().endswith(":"):
            assert lines[i - 1].lstrip().startswith("#"), f"{stage}.yaml: {line!r} has no comment"
    assert yaml.safe_load("\n".join(lines))


def test_a_bad_curriculum_is_refused_in_one_line(tmp_path):
    for extra, message in ((["curriculum=[oracle,fly]"], "curriculum=['oracle', 'fly'] is invalid"),
                           (["curriculum=[]"], "curriculum=[] is invalid"),
                           (["preset=loop", "stage=curriculum"], "names one stage"),
                           # a setting only a later stage reads, refused before any stage trains
                           (["loss.reader_kl_weight=-1"], "loss.reader_kl_weight=-1 must be"),
                           # the int8 LM has no backward: refused before the oracle trains
                           (["engine.dtype=int8"], "engine.dtype=int8 runs the frozen LM")):
        proc = run(curriculum_args(tmp_path / "run", tmp_path / "traces", *extra))
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr[-2000:]
        assert not any((tmp_path / "run").rglob("*")), "a refused run wrote into its folder"
