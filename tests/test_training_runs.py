"""The dagger_bc recipe run end to end (tiny engine, small backbones): smoke runs per backbone,
kill and resume, refused runs, frozen backbones, the README's commands, compare_runs and the
paper config."""

import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import time

import pytest
import torch

from compass_rl.checkpoint import load_checkpoint
from compass_rl.training.profile import PHASES
from compass_rl.modules import BACKBONES

from recipe_runs import ONE_RUN, ROOT, recipe_args, run


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_recipe_smoke_run_per_backbone(tmp_path, name):
    config = BACKBONES[name]  # the full loop, or the furthest stage an ablation trains in
    stage = "loop" if "loop" in config.stages else config.stages[-1]
    proc = run(recipe_args(tmp_path / "run", tmp_path / "traces", f"backbone={name}",
                           f"stage={stage}", f"model.context={config.contexts[-1]}",
                           "train.epochs=2"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["stage"] == stage and summary["backbone"] == name
    assert (tmp_path / "run" / "checkpoints" / "last.pt").is_file()
    assert (tmp_path / "run" / "logs" / "scalars" / "train" / "loss.csv").is_file()
    assert (tmp_path / "run" / "training_curves.png").stat().st_size > 10_000
    hparams = next((tmp_path / "run" / "logs" / "texts").glob("hparams*")).read_text()
    assert "train.lr: 0.001" in hparams and f"backbone.name: {name}" in hparams
    assert "model.goal.deep: true" in hparams.lower()
    state = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert state["epoch"] == 2 and state["fingerprint"]["backbone"]["name"] == name
    # the run's wall time, split into its phases (benchmarks/train_profile.py reads them)
    phases = summary["phases_s"]
    assert list(phases) == list(PHASES) and all(s >= 0 for s in phases.values())
    assert phases["update"] > 0 and phases["test flights"] > 0
    assert sum(phases.values()) == pytest.approx(summary["wall_s"], abs=0.1)
    if name == "mast":
        table = run([sys.executable, "benchmarks/train_profile.py", str(tmp_path / "run")])
        assert table.returncode == 0 and "| run | update |" in table.stdout, table.stderr
    # fly.py flies the checkpoint on a command it never saw, thinking on the spot.
    fly = run([sys.executable, "recipes/fly.py", f"checkpoint={tmp_path / 'run/checkpoints/last.pt'}",
               "command=go the opposite of South", "n_agents=8", "duration=2", "progress=false",
               f"out_dir={tmp_path / 'fly'}"])
    assert fly.returncode == 0, fly.stderr[-3000:]
    assert json.loads(fly.stdout.strip().splitlines()[-1])["policy"] == f"{stage}-{name}"


def _weights(path):
    return load_checkpoint(path)["policy"]


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["oracle", "language"])  # step sampler, slice sampler
def test_kill_and_resume_equals_an_uninterrupted_run(tmp_path, stage):
    common = (f"stage={stage}", "train.epochs=4", "checkpoint.every=2", "eval.every=2")
    whole = run(recipe_args(tmp_path / "whole", tmp_path / "traces", *common))
    assert whole.returncode == 0, whole.stderr[-3000:]
    killed_dir = tmp_path / "killed"
    proc = subprocess.Popen(recipe_args(killed_dir, tmp_path / "traces", *common), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = killed_dir / "checkpoints" / "last.pt"
    deadline = time.time() + 300
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert load_checkpoint(ckpt)["epoch"] == 2, "the run finished before it could be killed"
    resumed = run(recipe_args(killed_dir, tmp_path / "traces", *common, "resume=true"))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    a, b = _weights(tmp_path / "whole/checkpoints/last.pt"), _weights(ckpt)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_bad_runs_fail_clearly_and_overwrite_nothing(tmp_path):
    first = run(recipe_args(tmp_path / "run", tmp_path / "traces", "stage=oracle", "train.epochs=1"))
    assert first.returncode == 0, first.stderr[-3000:]
    ckpt = tmp_path / "run" / "checkpoints" / "last.pt"
    stamp = ckpt.stat().st_mtime_ns
    again = run(recipe_args(tmp_path / "run", tmp_path / "traces", "stage=oracle", "train.epochs=1"))
    assert again.returncode != 0 and "resume=true" in again.stderr
    other = run(recipe_args(tmp_path / "run", tmp_path / "traces", "stage=oracle",
                            "train.epochs=2", "resume=true", "backbone=gnn"))
    assert other.returncode != 0 and "backbone.name: 'mast' -> 'gnn'" in other.stderr
    assert ckpt.stat().st_mtime_ns == stamp
    unknown = run(recipe_args(tmp_path / "x", tmp_path / "traces", "backbone=transformer"))
    assert unknown.returncode != 0 and "mast" in unknown.stderr and "gnn" in unknown.stderr


@pytest.mark.slow
def test_a_frozen_backbone_keeps_the_oracle_and_the_reader_learns(tmp_path):
    oracle = run(recipe_args(tmp_path / "oracle", tmp_path / "traces", "stage=oracle",
                             "train.epochs=1"))
    assert oracle.returncode == 0, oracle.stderr[-3000:]
    start = f"init_from={tmp_path / 'oracle/checkpoints/last.pt'}"
    frozen = run(recipe_args(tmp_path / "language", tmp_path / "traces", "stage=language",
                             "model.context=command", "train.epochs=1", "train.backbone_lr=0",
                             start))
    assert frozen.returncode == 0, frozen.stderr[-3000:]
    before, after = _weights(tmp_path / "oracle/checkpoints/last.pt"), _weights(
        tmp_path / "language/checkpoints/last.pt")
    backbone = [k for k in before if k.startswith("backbone.")]
    assert backbone and all(torch.equal(before[k], after[k]) for k in backbone)
    # the optimiser holds g, the reader and psi, and nothing of the backbone
    groups = load_checkpoint(tmp_path / "language/checkpoints/last.pt")["optimizer"]["param_groups"]
    learned = [k for k in after if k.split(".")[0] in ("reader", "feedback") or k in ("reasoner.goal", "reasoner.goal_layers")]
    assert sum(len(g["params"]) for g in groups) == len(learned)
    # nothing to keep: the oracle stage, no init_from, or a backbone init_from cannot fill
    for extra, message in ((("stage=oracle", start), "stage=language or loop"),
                           (("stage=language",), "init_from="),
                           (("stage=language", "model.context=latent", start), "does not hold")):
        bad = run(recipe_args(tmp_path / "bad", tmp_path / "traces", "train.epochs=1",
                              "train.backbone_lr=0", *extra))
        assert bad.returncode != 0 and message in bad.stderr, bad.stderr[-2000:]


@pytest.mark.slow
def test_readme_training_commands_run(tmp_path):
    """The README's training block, verbatim but on the tiny engine, small and short: the
    curriculum, the paper's g, and a flight of the first one's release."""
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## Training.*?```bash\n(.*?)```", readme, re.S).group(1)
    lines = [line.strip() for line in block.replace("\\\n", " ").splitlines() if line.strip()]
    assert [line.split()[1] for line in lines] == ["recipes/dagger_bc.py"] * 2 + ["recipes/fly.py"]
    small = [a for a in recipe_args("X", tmp_path / "traces", "train.epochs=1")[2:]
             if a not in ("out_dir=X", ONE_RUN)]
    for line in lines:
        line = line.replace("outputs/", f"{tmp_path}/")
        extra = small if "dagger_bc" in line else ["n_agents=8", "duration=2", "progress=false",
                                                  f"out_dir={tmp_path}/fly"]
        proc = subprocess.run(["bash", "-c", f"{shlex.quote(sys.executable)} {line[7:]} "
                               + " ".join(shlex.quote(a) for a in extra)],
                              cwd=ROOT, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, f"{line}\n{proc.stderr[-3000:]}"
    # the loop stage keeps the z statistics its reader was fitted on in the language stage
    language, loop = (_weights(tmp_path / f"train/compass/{s}/checkpoints/last.pt")
                      for s in ("language", "loop"))
    assert torch.equal(language["reasoner.z_mean"], loop["reasoner.z_mean"])
    # g's vectors per layer in the release, the paper's g alone in its preset
    paper = _weights(tmp_path / "train/paper_g/loop/checkpoints/last.pt")
    deep = sorted(k for k in loop if k not in paper)
    assert deep and all("goal" in k for k in deep)


def _flights(errors: list[float]) -> list[dict]:
    return [{"prompt": f"command {i}", "klass": "plain", "target_speed": 5.0,
             "heading_error_deg": e} for i, e in enumerate(errors)] + [
        {"prompt": "stop", "klass": "hold", "target_speed": 0.0, "heading_error_deg": None}]


def test_compare_runs_tables_runs_against_the_targets_with_intervals_and_pairs(tmp_path):
    errors = {"oracle": [0.5] * 20, "language": [12.0] * 12 + [1.0] * 8}
    for name, heading, stop in (("oracle", 0.5, 0.05), ("language", 12.0, 0.9)):
        misread = 0.6 if name == "language" else 0.0
        summary = {"stage": name, "heading_error_deg": heading, "one_fragment_rate": 0.95,
                   "misread_rate": misread, "mean_speed": 5.1, "stop_max_speed": stop,
                   "wall_s": 60.0, "by_class": {"plain": {"heading_error_deg": heading,
                                                          "misread_rate": misread,
                                                          "flights": 20}}}
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.json").write_text(
            json.dumps({"summary": summary, "per_flight": _flights(errors[name])}))
    proc = run([sys.executable, "recipes/compare_runs.py", str(tmp_path / "oracle"),
                str(tmp_path / "language"), "--out", str(tmp_path / "all.json")])
    assert proc.returncode == 0, proc.stderr
    rows = proc.stdout.strip().splitlines()
    # every oracle flight reads 0.5° off: the interval is that value; none of 20 misread
    assert "0.50° (0.50° to 0.50°)" in rows[2] and "0% (0% to 16%)" in rows[2]
    assert "✗" not in rows[2]
    assert "12.00° (" in rows[3] and "60% (39% to 78%) ✗" in rows[3]
    assert "0.900 m/s ✗" in rows[3]
    # the per-class rows get their class's intervals from the flights
    plain = next(r for r in rows if r.startswith("| language | plain |"))
    assert "| language | plain | 12.00° (" in plain and "60% (39% to 78%) ✗" in plain
    # 12 flights misread by the language run only: McNemar's exact p = 2 / 2**12
    assert "| language | oracle | 20 | 0 | 12 | 0 | 0.00049 | +11.50° |" in proc.stdout
    out = json.loads((tmp_path / "all.json").read_text())
    assert len(out["runs"]) == 2 and out["paired"][0]["misread_only_a"] == 12
    # two runs of one name are told apart by their parent folders in every table
    for demo, stage in (("demo-a", "language"), ("demo-b", "oracle")):
        (tmp_path / demo).mkdir()
        (tmp_path / stage).rename(tmp_path / demo / "loop")
    same = run([sys.executable, "recipes/compare_runs.py", str(tmp_path / "demo-a" / "loop"),
                str(tmp_path / "demo-b" / "loop")])
    assert same.returncode == 0, same.stderr
    assert "| demo-a/loop | language |" in same.stdout and "| demo-b/loop | oracle |" in same.stdout
    assert "| demo-b/loop | demo-a/loop | 20 | 0 | 0 | 12 |" in same.stdout
    missing = run([sys.executable, "recipes/compare_runs.py", str(tmp_path / "nowhere")])
    assert missing.returncode != 0 and "train that run first" in missing.stderr


@pytest.mark.slow
def test_precision_flights_compare_a_trained_checkpoint_in_both_dtypes(tmp_path):
    trained = run(recipe_args(tmp_path / "language", tmp_path / "traces", "stage=language",
                              "train.epochs=1", "compute_dtype=float32", "engine.dtype=float32"))
    assert trained.returncode == 0, trained.stderr[-3000:]
    summary = json.loads(trained.stdout.strip().splitlines()[-1])
    assert (summary["engine_dtype"], summary["compute_dtype"]) == ("float32", "float32")
    assert summary["peak_rss_gb"] > 0
    proc = run([sys.executable, "benchmarks/precision_flights.py",
                str(tmp_path / "language/checkpoints/last.pt"), "--emulated"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    assert lines[-1].startswith("precision_bf16_speedup_vs_fp32=")  # bfloat16's lines last
    values = dict(line.split("=") for line in lines if line.startswith("precision_"))
    for tag in ("precision_", "precision_int8_"):  # bfloat16's names carry no dtype
        assert re.fullmatch(r"\d+\.\d+", values[f"{tag}max_heading_diff_deg"])
        assert re.fullmatch(r"\d+", values[f"{tag}fragments_differ"])
        assert re.fullmatch(r"[+-]\d+\.\d+", values[f"{tag}median_heading_error_diff_deg"])
        assert re.fullmatch(r"\d+", values[f"{tag}misread_set_differs"])
    assert re.fullmatch(r"\d+\.\d+", values["precision_int8_speedup_vs_fp32"])
    for dtype in ("float32", "bfloat16", "int8"):
        fraction = float(values[f"precision_{dtype}_latent_matmul_fraction"])
        assert math.isfinite(fraction) and fraction > 0
    assert sum(line.startswith("| ") for line in lines) >= 2 + 3  # header, rule, 3 test flights


@pytest.mark.slow
def test_paper_config_runs_end_to_end_with_a_bounded_prefix_cache(tmp_path):
    """``--config-name dagger_bc_paper`` itself (the full loop, z into MAST, seven classes,
    k traces per prompt, BC alone), with only sizes overridden: the prefix cache holds fewer
    programs than the run reads, so programs are encoded on demand and evicted."""
    # float32 on every CPU, so the budget means the same slots everywhere: 56 programs of
    # 285 tokens, 18 of them read per reasoning step, 29 slots
    args = [a for a in recipe_args(tmp_path / "run", tmp_path / "traces", "train.epochs=1",
                                   "engine.dtype=float32", "traces.cache_gb=0.0085")
            if a != ONE_RUN]  # the paper config names its own stage
    proc = run([*args[:2], "--config-name", "dagger_bc_paper", *args[2:]])
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["stage"] == "loop" and summary["backbone"] == "mast"
    plan = next(line for line in proc.stderr.splitlines() if line.startswith("prefix cache:"))
    programs, slots = (int(re.search(rf"(\d+) {w}", plan).group(1)) for w in ("programs", "slots"))
    assert 0 < slots < programs, plan
    saved = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    cfg = saved["config"]
    assert cfg["model"]["context"] == "latent" and cfg["loss"]["aux_weight"] == 0.0
    assert len(cfg["data"]["classes"]) == 7 and cfg["traces"]["k"] == 2
