"""The shipped release (compass_rl/weights/): its manifest, its provenance, and its flights."""

import json
import shlex
import subprocess
import sys

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from compass_rl.checkpoint import load_checkpoint, upgrade_config
from compass_rl.config import EnvConfig
from compass_rl.envs.builders import make_schedule
from compass_rl.evaluation.flight import fly_and_score, set_gate
from compass_rl.modules.gate import MIN_CONFIDENCE
from compass_rl.release import MANIFEST, METRICS, RELEASES, WEIGHTS, sha256, verify_release
from compass_rl.training.runs import resume_changes
from compass_rl.policies import load_trained_policy
from recipe_runs import ROOT

RELEASE = RELEASES / "compass"
CLASSES = ["plain", "abbreviation", "opposite", "map", "clock", "numeric", "hold"]
#: a concept (zero-shot class) the release reads with a confidence of about 0.2
DOUBTFUL = "move toward the Arctic"
#: settings of a run that steer no training step
BOOKKEEPING = ("out_dir", "init_from", "resume", "progress")


def manifest(name="compass"):
    return json.loads((RELEASES / name / MANIFEST).read_text())


def test_the_release_is_small_and_its_manifest_vouches_for_its_weights():
    m = manifest()
    total = sum(p.stat().st_size for p in RELEASES.rglob("*") if p.is_file())
    assert total <= 25 * 2**20, f"compass_rl/weights holds {total / 2**20:.1f} MB"
    assert sha256(RELEASE / WEIGHTS) == m["sha256"] and m["bytes"] == (RELEASE / WEIGHTS).stat().st_size
    state = torch.load(RELEASE / WEIGHTS, map_location="cpu", weights_only=True)
    assert set(state) == {"fingerprint", "epoch", "policy", "config"}  # no optimiser, no buffers
    assert m["clean"] and len(m["commit"]) == 40 and m["command"].startswith(
        "python recipes/dagger_bc.py")
    assert m["engine"]["name"] == "gemma3-270m" and len(m["engine"]["file_sha256"]) == 64
    assert set(m["wall_s"]) == {"oracle", "reader", "language", "loop", "total"}
    assert m["metrics"]["flights"] == 102 and m["metrics"]["stage"] == "loop"
    flights = json.loads((RELEASE / METRICS).read_text())
    assert flights["summary"] == m["metrics"] and len(flights["per_flight"]) == 102


def test_the_release_is_what_the_recipe_trains_with_no_argument():
    """Its config is the loop preset of ``python recipes/dagger_bc.py``'s defaults, given
    only the overrides its manifest's command names."""
    m = manifest()
    overrides = [a for a in shlex.split(m["command"])[2:]
                 if a.split("=")[0] not in BOOKKEEPING]
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose(config_name="dagger_bc", overrides=["preset=loop", *overrides])
    now = OmegaConf.to_container(cfg, resolve=True)
    now.pop("hydra", None)
    changed = [c for c in resume_changes(upgrade_config(m["config"]), now)
               if c.split(":")[0].split(".")[0] not in BOOKKEEPING
               and not c.startswith("backbone.encoder_hidden")]
    assert changed == []


def _median_flight(per_flight, klass):
    flights = [f for f in per_flight if f["klass"] == klass]
    key = "mean_speed" if klass == "hold" else "heading_error_deg"
    return sorted(flights, key=lambda f: f[key])[(len(flights) - 1) // 2]


@pytest.mark.slow
def test_the_released_weights_fly_every_training_class():
    """One test prompt per training class (its median flight in the release's own test
    flights), flown at N = 16 for 12 s with the confidence gate at its default: within 10°
    of the command, or a stop, and none held; a concept the release cannot read is held."""
    verify_release(RELEASE)
    per_flight = json.loads((RELEASE / METRICS).read_text())["per_flight"]
    picks = {k: _median_flight(per_flight, k) for k in CLASSES}
    schedules = {k: make_schedule(command=f["prompt"]) for k, f in picks.items()}
    schedules["doubtful"] = make_schedule(command=DOUBTFUL)
    policy = load_trained_policy(RELEASE / WEIGHTS,
                                 commands=[s.commands[0] for s in schedules.values()])
    assert set_gate(policy, None) == MIN_CONFIDENCE
    for i, (klass, schedule) in enumerate(schedules.items()):
        config = EnvConfig(n_agents=16, batch_size=1, seed=100 + i)
        _, (metrics,) = fly_and_score(policy, env_config=config, schedule=schedule,
                                      duration=12.0, settle_window=4.0)
        if klass == "doubtful":
            assert metrics["confidence"] < MIN_CONFIDENCE and metrics["held_share"] == 1.0
            assert metrics["final_mean_speed"] < 0.05, metrics
            continue
        assert metrics["held_share"] == 0.0, (picks[klass]["prompt"], metrics["confidence"])
        if klass == "hold":
            assert metrics["mean_speed"] < 0.3, (picks[klass]["prompt"], metrics["mean_speed"])
        else:
            assert metrics["heading_error_deg"] <= 10.0, (picks[klass]["prompt"], metrics)
        # a few robots the random start scatters beyond r_c may fly on alone at N = 16
        assert metrics["largest_fragment_share"] >= 0.5, (picks[klass]["prompt"], metrics)


@pytest.mark.slow
def test_make_demo_flies_the_release_end_to_end(tmp_path):
    """``make demo`` itself, on the released weights, at small sizes."""
    small = ("n_agents=16 duration=4 settle_window=2 progress=false flights.n1024.n_agents=64 "
             "flights.n1024.duration=3 flights.n1024.settle_window=2 flights.stop_switch.switch_at=2")
    proc = subprocess.run(["make", "--no-print-directory", "demo", f"DEMO={tmp_path}",
                           f"DEMO_ARGS={small}", f"PY={sys.executable}"], cwd=ROOT,
                          capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = (tmp_path / "report.md").read_text()
    assert report.strip() in proc.stderr and "The release's own test flights (102 flights" in report
    rows = json.loads((tmp_path / "metrics.json").read_text())["flights"]
    result = json.loads(proc.stdout.splitlines()[-1])  # make's echo of the command, then it
    assert result == {"report": str(tmp_path / "report.md"), "flights": rows}
    assert {r["klass"] for r in rows} >= {*CLASSES, "vague"} and len(rows) == 10
    for r in rows:
        assert (tmp_path / r["flight"] / "headline.png").stat().st_size > 10_000
        assert np.isfinite(r["mean_speed"])
    assert (tmp_path / "stop_switch" / "flight.gif").is_file()
    assert load_checkpoint(RELEASE / WEIGHTS)["config"]["stage"] == "loop"
