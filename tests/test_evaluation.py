"""recipes/evaluate.py: every experiment end to end on tiny checkpoints, the report and its
reference table, and bad input."""

import csv
import json
import re
import socket
import statistics
import sys

import pytest
from conftest import manual_text
from recipe_runs import ROOT, recipe_args, run

from compass_rl.evaluation import evaluate as evaluation, experiments
from compass_rl.config import ExpertConfig
from compass_rl.evaluation.evaluate import (PAPER_REFERENCE, Comparison, EvalContext, Section,
                                   check_memory, no_data_message)
from compass_rl.evaluation.experiments import EXPERIMENTS
from compass_rl.evaluation.llm_controller import LLMControllerConfig

PAPER = ROOT.parent / "shared" / "seed" / "000_9b238de4727905b9.txt"


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """A tiny-engine COMPASS (language stage) and a no-communication checkpoint."""
    base = tmp_path_factory.mktemp("runs")
    out = {}
    for name, policy in (("compass", "mast"), ("nocomm", "nocomm")):
        proc = run(recipe_args(base / name, base / "traces", f"backbone={policy}",
                               "stage=language", "train.epochs=1"))
        assert proc.returncode == 0, proc.stderr[-3000:]
        out[name] = base / name / "checkpoints" / "last.pt"
    return out


def evaluate(*args, timeout=900):
    return run([sys.executable, "recipes/evaluate.py", "scale=tiny", "progress=false", *args],
               timeout=timeout)


@pytest.mark.slow
def test_every_experiment_writes_csv_figures_and_its_report_section(tiny_runs, tmp_path):
    out = tmp_path / "eval"
    proc = evaluate("experiment=all", f"checkpoint={tiny_runs['compass']}",
                    f"baselines.nocomm={tiny_runs['nocomm']}", f"out_dir={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["sections"] == list(EXPERIMENTS)
    report = (out / "report.md").read_text()
    for name in EXPERIMENTS:
        folder = out / name
        assert (folder / f"{name}.md").is_file()
        if name == "centralized_llm":  # not configured: the section says so
            assert "Not flown: no llm.model configured" in (folder / f"{name}.md").read_text()
            continue
        if name == "feedback":  # a language-stage policy has no loop to measure
            assert "Not measured: the checkpoint is a language-stage policy" in report
            continue
        assert (folder / f"{name}.csv").read_text().count("\n") >= 2, name
        assert (folder / f"{name}.png").stat().st_size > 5_000, name
    # the scalability table has COMPASS, the expert and the ablation at every N
    scal = (out / "scalability" / "scalability.csv").read_text()
    assert {line.split(",")[0] for line in scal.splitlines()[1:]} == {"compass", "expert", "nocomm"}
    assert "language_only (no checkpoint given" in report
    # the engine table: COMPASS-MLP trained on the engine by the recipe and flown at N = 1
    engine_row = next(csv.DictReader((out / "engines" / "engines.csv").open()))
    assert engine_row["engine"] == "tiny" and int(engine_row["flights"]) == 4
    assert float(engine_row["median_error_deg"]) >= 0 and float(engine_row["latency_ms"]) > 0
    assert (out / "engines" / "runs" / "tiny" / "metrics.json").is_file()
    # the engine asked directly, beside the policy flown on the same classes in this run
    concept = [float(r["heading_error_deg"]) for r in
               csv.DictReader((out / "generalization" / "generalization.csv").open())
               if r["category"] == "concept"]
    ceiling = (out / "ceiling" / "ceiling.md").read_text()
    assert f"| {statistics.median(concept):.1f}°, " in ceiling, ceiling
    assert f"({len(concept)} flights)" in ceiling and "not flown in this run" not in ceiling
    assert [r["set"] for r in csv.DictReader((out / "ceiling" / "ceiling.csv").open())] == (
        ["concept"] * 2 + ["secondary"] * 2 + ["numeric"] * 3)
    # ours against the paper's, cell by cell, with a verdict
    assert report.count("Ours against the paper:") == 4
    assert re.search(r"\| COMPASS median heading error, N = 8 \| [\d.]+° \| 2.79° \| ", report)
    # every reference number is in the report, beside ours
    for rows in PAPER_REFERENCE.values():
        for quantity, value in rows:
            assert f"| {quantity} | {value} |" in report


@pytest.mark.slow
def test_feedback_experiment_measures_what_a_trained_loop_moves(tiny_runs, tmp_path):
    loop = tmp_path / "loop"
    proc = run(recipe_args(loop, tmp_path / "traces", "stage=loop", "train.epochs=1",
                           f"init_from={tiny_runs['compass']}"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path / "eval"
    proc = evaluate("experiment=feedback", f"checkpoint={loop / 'checkpoints' / 'last.pt'}",
                    f"out_dir={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = list(csv.DictReader((out / "feedback" / "feedback.csv").open()))
    moving = ["plain", "abbreviation", "opposite", "map", "clock", "numeric"]
    assert [r["class"] for r in rows] == moving
    for r in rows:  # the loop stage's updates moved ψ off its silent start: z and a follow
        assert float(r["steps"]) == 2 and float(r["feedback_norm"]) > 0
        assert float(r["dz_feedback"]) > 0 and float(r["dz_dpi"]) > 0
        assert float(r["action_change"]) > 0
    text = (out / "feedback" / "feedback.md").read_text()
    assert re.search(r"ψ's output layer has norm [\d.e-]+", text)
    assert (out / "feedback" / "feedback.png").stat().st_size > 5_000
    proc = evaluate("experiment=feedback", f"checkpoint={loop / 'checkpoints' / 'last.pt'}",
                    "scale.feedback.eps=0", f"out_dir={tmp_path / 'refused'}")
    assert proc.returncode != 0 and "eps must be > 0" in proc.stderr


EXCERPTS = ROOT / "tests" / "data" / "paper_excerpts.txt"
#: Which excerpt of the paper each reference row is copied from (a word it must contain).
SOURCES = {
    "COMPASS median heading error, N = 8": "$N=8$",
    "COMPASS median heading error, N = 1024": "$N=1024$",
    "language-only ablation, N = 64: fragments": "groups",
    "language-only ablation, N = 64: mean speed": "average velocity",
    "median heading error, in-training templates (16 flights)": "in-training",
    "median heading error, held-out templates (16 flights)": "in-training",
    "median heading error, concept prompts (16 flights)": "in-training",
    "residual drift speed after stop": "drift velocity",
    "cardinals (trained): trials / in sector / median error": "Cardinals (trained)",
    "intercardinals (trained): trials / in sector / median error": "Intercardinals (trained)",
    "secondary intercardinals (zero-shot): trials / in sector / median error": "Sec.",
    "numeric bearings (zero-shot): trials / median error": "Numeric bearings",
    "secondary intercardinals: mean ± std error": "7.96",
    "Qwen3-0.6B (ref): ℓ / d_LM / err. (v. ref) / latency / VRAM": "Qwen3-0.6B",
    "Qwen3-1.7B: ℓ / d_LM / err. (v. ref) / latency / VRAM": "Qwen3-1.7B",
    "Qwen3-4B: ℓ / d_LM / err. (v. ref) / latency / VRAM": "Qwen3-4B",
}


def test_reference_table_matches_the_paper():
    """Every number of PAPER_REFERENCE is in the paper sentence or table row it cites; the
    excerpts are verbatim from the paper (checked against it where the paper is present)."""
    lines = [l for l in EXCERPTS.read_text().splitlines() if l and not l.startswith("#")]
    if PAPER.is_file():
        flat = " ".join(PAPER.read_text().split())
        assert all(line in flat for line in lines)
    rows = {q: v for block in PAPER_REFERENCE.values() for q, v in block if q != "finding"}
    assert set(rows) == set(SOURCES)
    for quantity, value in rows.items():
        source = next(l for l in lines if SOURCES[quantity] in l)
        for number in re.findall(r"\d+(?:\.\d+)?", value):
            assert re.search(rf"(?<![\d.]){re.escape(number)}(?![\d])", source), (quantity, number)


def test_rose16_and_probe_draws_are_spread_evenly_over_their_headings():
    from collections import Counter

    from compass_rl.language.corpus import build_corpus
    from compass_rl.evaluation.engine_table import probe_sets

    corpus = build_corpus(0)
    trials = {"cardinals": 8, "intercardinals": 8, "secondary intercardinals": 16,
              "numeric bearings": 8}
    families = experiments.rose16_prompts(corpus, trials, seed=0)
    counts = {f: Counter(p.heading for p in prompts) for f, prompts in families.items()}
    assert counts["cardinals (trained)"] == Counter({h: 2 for h in (0.0, 90.0, 180.0, 270.0)})
    assert counts["intercardinals (trained)"] == Counter({h: 2 for h in (45.0, 135.0, 225.0, 315.0)})
    assert counts["secondary intercardinals (zero-shot)"] == Counter(
        {22.5 + 45 * k: 2 for k in range(8)})
    bearings = families["numeric bearings (zero-shot)"]
    assert sorted(round(p.heading / 45) % 8 for p in bearings) == list(range(8))
    assert all(p.heldout_template for p in bearings)
    assert families == experiments.rose16_prompts(corpus, trials, seed=0)
    train, tests = probe_sets(corpus, {"train_prompts": 16, "test_prompts": 8}, seed=0)
    for drawn in [train, *tests.values()]:
        assert Counter(p.heading for p in drawn) == Counter(
            {h: len(drawn) // 4 for h in (0.0, 90.0, 180.0, 270.0)})


def test_engine_table_reuses_a_run_only_under_its_recorded_settings(tmp_path):
    from types import SimpleNamespace

    from compass_rl.evaluation.engine_table import RUN_SETTINGS, train_compass

    ctx = SimpleNamespace(settings={}, seed=0)
    run_dir = tmp_path / "runs" / "tiny"
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "last.pt").write_bytes(b"weights")
    (run_dir / "metrics.json").write_text("{}")
    overrides = ["stage=language", "train.epochs=3"]
    with pytest.raises(ValueError, match=rf"has no {RUN_SETTINGS} .*remove it or choose another "
                                         r"out_dir.*engines.checkpoints.tiny="):
        train_compass(ctx, "tiny", tmp_path / "runs", overrides)
    (run_dir / RUN_SETTINGS).write_text(json.dumps(
        {"engine": "tiny", "seed": 0, "overrides": ["stage=language", "train.epochs=1"]}))
    with pytest.raises(ValueError, match="trained with other overrides"):
        train_compass(ctx, "tiny", tmp_path / "runs", overrides)
    assert (run_dir / "checkpoints" / "last.pt").read_bytes() == b"weights"  # left as it was
    (run_dir / RUN_SETTINGS).write_text(json.dumps(
        {"engine": "tiny", "seed": 0, "overrides": overrides}))
    reused = train_compass(ctx, "tiny", tmp_path / "runs", overrides)
    assert reused == run_dir / "checkpoints" / "last.pt"


def test_unknown_experiment_lists_the_names(tmp_path):
    proc = evaluate("experiment=swarm_dance", f"out_dir={tmp_path}")
    assert proc.returncode != 0
    assert "experiment='swarm_dance' is unknown: choose one of" in proc.stderr
    assert all(name in proc.stderr for name in EXPERIMENTS)


@pytest.mark.slow
def test_checkpoint_of_another_engine_is_refused(tiny_runs, tmp_path):
    proc = evaluate("experiment=stop_switch", f"checkpoint={tiny_runs['compass']}",
                    "engine=smollm2", f"out_dir={tmp_path}")
    assert proc.returncode != 0
    assert re.search(r"engine=smollm2 but .* another engine", proc.stderr)
    assert not (tmp_path / "report.md").exists()


@pytest.mark.slow
def test_diversity_flies_the_hard_phrasings_of_the_class_it_is_given(tiny_runs, tmp_path):
    proc = evaluate("experiment=diversity", f"checkpoint={tiny_runs['compass']}",
                    "scale.diversity.hard_class=clock", f"out_dir={tmp_path / 'clock'}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(tmp_path / "clock" / "diversity" / "diversity.csv", newline="") as f:
        setups = {row["setup"] for row in csv.DictReader(f)}
    assert setups == {"same clock prompt", "four clock phrasings", "four phrasings, one easy"}
    assert "o'clock" in (tmp_path / "clock" / "diversity" / "diversity.md").read_text()
    proc = evaluate("experiment=diversity", f"checkpoint={tiny_runs['compass']}",
                    "scale.diversity.hard_class=numeric", f"out_dir={tmp_path / 'numeric'}")
    assert proc.returncode != 0
    assert "fewer than 4 numeric phrasings" in proc.stderr.strip().splitlines()[-1]


def test_missing_checkpoint_is_refused_before_flying(tmp_path):
    proc = evaluate("experiment=stop_switch", f"checkpoint={tmp_path / 'nope.pt'}",
                    f"out_dir={tmp_path}")
    assert proc.returncode != 0 and "no checkpoint at" in proc.stderr


def test_memory_is_estimated_before_a_flight():
    check_memory(n_agents=64, fleets=1, steps=300)
    with pytest.raises(MemoryError, match=r"N=1000000 .* GiB .* lower N"):
        check_memory(n_agents=1_000_000, fleets=1, steps=300)



@pytest.mark.slow
def test_readme_evaluation_commands_run(tiny_runs, tmp_path):
    """README "Evaluation", verbatim but on the tiny checkpoints and scale=tiny."""
    readme = manual_text()
    block = re.search(r"## Evaluation.*?```bash\n(.*?)```", readme, re.S).group(1)
    for k, line in enumerate(l for l in block.splitlines() if l.strip()):
        args = line.split()
        assert args[:2] == ["python", "recipes/evaluate.py"]
        args = [a.replace("outputs/train/compass/release", str(tiny_runs["compass"]))
                .replace("outputs/baselines/nocomm/checkpoints/last.pt", str(tiny_runs["nocomm"]))
                for a in args[2:]]
        if not any(a.startswith("checkpoint=") for a in args):  # the released weights
            args.append(f"checkpoint={tiny_runs['compass']}")
        if "experiment=all" in args:
            args.append("experiment=stop_switch")  # the full set runs in the test above
        proc = evaluate(*args, f"out_dir={tmp_path / str(k)}")
        assert proc.returncode == 0, f"{line}\n{proc.stderr[-3000:]}"
        assert (tmp_path / str(k) / "report.md").is_file()


def test_comparison_says_where_ours_is_worse():
    assert Comparison("e", 3.0, 1.0).verdict() == "**worse than the paper**"
    assert Comparison("e", 0.5, 1.0).verdict() == "better than the paper"
    assert Comparison("e", 1.02, 1.0).verdict() == "on par"
    assert Comparison("rate", 50.0, 75.0, higher_is_better=True).verdict() == \
        "**worse than the paper**"
    assert Comparison("e", None, 1.0).verdict() == "not measured"


@pytest.mark.slow
def test_centralized_llm_experiment_against_a_real_local_server(tiny_runs, smollm2_server,
                                                                 tmp_path):
    url, folder = smollm2_server
    out = tmp_path / "eval"
    proc = evaluate("experiment=centralized_llm", f"checkpoint={tiny_runs['compass']}",
                    "llm.enabled=true", f"llm.base_url={url}", f"llm.model={folder}",
                    "llm.max_retries=0", "llm.max_tokens=32", f"out_dir={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = (out / "centralized_llm" / "centralized_llm.csv").read_text().splitlines()
    assert rows[0].startswith("policy,n_agents,nn_cv,retries")
    assert [r.split(",")[0] for r in rows[1:]] == ["compass", "llm/baseline"]  # N = 2
    assert float(rows[2].split(",")[5]) > 0  # the LLM's latency was measured
    assert (out / "centralized_llm" / "centralized_llm.png").is_file()
    assert "llm/baseline" in (out / "report.md").read_text()


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # nothing listens here once the socket closes


def test_no_data_message_names_the_empty_experiments():
    full = Section("scalability", "Scalability", "a table")
    empty = Section("centralized_llm", "Centralised LLM", "errors", no_data="every LLM flight failed")
    assert no_data_message([full]) is None
    assert no_data_message([full, empty]) == ("no data from centralized_llm (every LLM flight "
                                              "failed)")


def test_centralized_llm_with_every_flight_failed_has_no_data(tmp_path, monkeypatch):
    real = evaluation.fly_policy

    def expert_for_compass(ctx, name, *args, **kwargs):  # no checkpoint needed
        return real(ctx, "expert" if name == "compass" else name, *args, **kwargs)

    monkeypatch.setattr(experiments, "fly_policy", expert_for_compass)
    llm = LLMControllerConfig(model="m", base_url=f"http://127.0.0.1:{_closed_port()}/v1",
                              timeout_s=5)
    ctx = EvalContext(out_dir=tmp_path, checkpoint=None, baselines={}, llm_config=llm,
                      llm_max_agents=8, env={"dt": 0.1}, expert_config=ExpertConfig(),
                      settings={"sizes": [2], "prompts": ["baseline"], "duration": 0.5})
    section = experiments.centralized_llm(ctx)
    assert section.no_data.startswith("every LLM flight failed: the LLM server at")
    assert "cannot be reached" in section.body  # the report still says what failed


@pytest.mark.slow
def test_evaluate_exits_with_an_error_when_an_experiment_has_no_data(tiny_runs, tmp_path):
    proc = evaluate("experiment=centralized_llm", f"checkpoint={tiny_runs['compass']}",
                    "llm.enabled=true", f"llm.base_url=http://127.0.0.1:{_closed_port()}/v1",
                    "llm.model=m", "llm.timeout_s=5", f"out_dir={tmp_path}")
    assert proc.returncode != 0
    assert "no data from centralized_llm (every LLM flight failed" in proc.stderr
    assert (tmp_path / "report.md").is_file()  # written first, so the failure can be read
