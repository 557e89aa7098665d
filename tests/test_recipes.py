"""Entry points run as a user runs them: fly.py, the benchmark, the README's commands."""

import json
import math
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import MANUAL, manual_text

ROOT = Path(__file__).resolve().parents[1]


def _run(args, **kwargs):
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600, **kwargs)


def assert_fraction(stdout: str, name: str) -> float:
    """The benchmark's ``<name>=<f>`` line: an achieved fraction of the matmul rate, a
    finite number above 0."""
    found = re.search(rf"^{name}=(\S+)$", stdout, re.M)
    assert found, f"no {name}= line"
    fraction = float(found.group(1))
    assert math.isfinite(fraction) and fraction > 0, found.group(0)
    return fraction


def test_fly_writes_metrics_and_figure(tmp_path):
    out = tmp_path / "fly"
    proc = _run(["recipes/fly.py", "policy=expert", "n_agents=32", "command=go east",
                 "duration=20", "settle_window=5", "progress=false", f"out_dir={out}"])
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["n_agents"] == 32 and summary["target_heading"] == 90.0
    assert summary["heading_error_deg"] < 0.5 and summary["fragments"] == 1
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["summary"] == summary and len(saved["per_fleet"]) == 1
    assert (out / "headline.png").stat().st_size > 10_000


def test_fly_free_text_with_heading_and_stop_switch(tmp_path):
    proc = _run(["recipes/fly.py", "policy=expert", "n_agents=16", "command=head for the hills",
                 "heading=200",
                 "switch_to=stop", "switch_at=5", "duration=10", "fleets=2", "progress=false",
                 f"out_dir={tmp_path}"])
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["target_speed"] == 0.0 and summary["heading_error_deg"] is None


@pytest.mark.parametrize("override, message", [
    ("command=do a barrel roll", "unknown command 'do a barrel roll'"),
    ("command=do not go north", "command 'do not go north' is ambiguous (a negation: not)"),
    ("command=north then south", "is ambiguous (different directions: north, south)"),
    ("command=" + "go north " * 40, "capped at 200"),
    ("n_agents=0", "n_agents=0 is invalid"),
    ("env.r_c=-1", "r_c=-1"),
    ("env.dt=0", "dt=0"),
    ("policy=nope", "policy='nope' is unknown"),
])
def test_fly_bad_input_fails_before_flying(tmp_path, override, message):
    proc = _run(["recipes/fly.py", override, "progress=false", f"out_dir={tmp_path}"])
    assert proc.returncode != 0
    assert message in proc.stderr
    assert not (tmp_path / "metrics.json").exists()


def _fly(out_dir, *args, **kwargs):
    return _run(["recipes/fly.py", "policy=expert", "n_agents=8", "duration=1", "settle_window=1",
                 "progress=false", f"out_dir={out_dir}", *args], **kwargs)


def test_fly_records_the_heading_in_0_360(tmp_path):
    proc = _fly(tmp_path, "command=head for the hills", "heading=400")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert summary["target_heading"] == 40.0 and saved["per_fleet"][0]["target_heading"] == 40.0
    assert saved["config"]["heading"] == 40.0


@pytest.mark.parametrize("how", ["file", "stdin", "quoted"])
def test_fly_takes_a_command_with_a_comma(tmp_path, how):
    text = "everyone, bear east now"
    (tmp_path / "command.txt").write_text(text + "\n")
    out = tmp_path / "fly"
    if how == "quoted":  # hydra's own quoting, as a shell passes it
        line = f"{shlex.quote(sys.executable)} recipes/fly.py policy=expert n_agents=8 duration=1 " \
               f"progress=false out_dir={out} 'command=\"{text}\"'"
        proc = subprocess.run(["bash", "-c", line], cwd=ROOT, capture_output=True, text=True,
                              timeout=600)
    elif how == "file":
        proc = _fly(out, f"command_file={tmp_path / 'command.txt'}")
    else:
        proc = _fly(out, "command_file=-", input=text)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["command"] == text and summary["target_heading"] == 90.0
    assert json.loads((out / "metrics.json").read_text())["config"]["command"] == text


def test_fly_command_file_must_exist(tmp_path):
    proc = _fly(tmp_path, f"command_file={tmp_path / 'nope.txt'}")
    assert proc.returncode != 0 and "is not a file: give the path of a text file" in proc.stderr
    assert not (tmp_path / "metrics.json").exists()


def test_fly_refuses_an_earlier_flight_unless_told_to_overwrite(tmp_path):
    assert _fly(tmp_path).returncode == 0
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in tmp_path.iterdir()}
    refused = _fly(tmp_path, "command=go west")
    assert refused.returncode != 0
    assert "holds an earlier flight (metrics.json, headline.png): give another out_dir, or " \
           "overwrite=true" in refused.stderr
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in tmp_path.iterdir()} == before
    replaced = _fly(tmp_path, "command=go west", "overwrite=true")
    assert replaced.returncode == 0, replaced.stderr
    assert json.loads((tmp_path / "metrics.json").read_text())["summary"]["command"] == "go west"


def test_readme_command_file_example_runs(tmp_path):
    """README "Flying": the command_file block, run by the shell (a short flight)."""
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## Flying.*?```bash\n.*?```.*?```bash\n(.*?)```", readme, re.S).group(1)
    script = block.replace("python recipes/fly.py", f"{shlex.quote(sys.executable)} "
                           f"{ROOT / 'recipes' / 'fly.py'}").replace("duration=30", "duration=1")
    proc = subprocess.run(["bash", "-c", f"{script.strip()} n_agents=8 progress=false "
                           f"out_dir={tmp_path / 'fly'}"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["command"] == "everyone, bear east now"


def test_env_step_benchmark_runs():
    proc = _run(["benchmarks/env_step.py", "--sizes", "16", "1024", "--fleets", "1",
                 "--native-steps", "2", "--vmas-steps", "1"])
    assert proc.returncode == 0, proc.stderr
    last = proc.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"env_speedup_vs_vmas_N1024=\d+(\.\d+)?", last)


def test_closed_loop_benchmark_runs():
    proc = _run(["benchmarks/closed_loop.py", "--engine", "tiny", "--robots", "16",
                 "--duration", "2", "--traces", "2", "--trace-tokens", "4",
                 "--dtypes", "float32,bfloat16,int8"])
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    for row in ("prefix computation", "latent updates", "backbone", "env", "real-time factor",
                "latent updates: achieved fraction of this CPU's matmul rate"):
        assert any(line.startswith(f"| {row}") for line in lines), row
    for dtype in ("float32", "bfloat16", "int8"):
        assert f"closed_loop_N16_2s_{dtype}_real_time_factor=" in proc.stdout
        assert re.search(rf"^closed_loop_N16_2s_{dtype}_latent_matmul_fraction=\d+\.\d+$",
                         proc.stdout, re.M)
    assert re.fullmatch(r"closed_loop_N16_2s_seconds=\d+(\.\d+)?", lines[-3])
    assert re.fullmatch(r"closed_loop_N16_2s_bf16_speedup_vs_fp32=\d+(\.\d+)?", lines[-2])
    assert re.fullmatch(r"closed_loop_N16_2s_int8_speedup_vs_fp32=\d+(\.\d+)?", lines[-1])


def test_wheel_maps_envs_and_modules_into_the_package(wheel_names):
    names = wheel_names
    for path in ("compass_rl/envs/flocking.py", "compass_rl/envs/vmas_scenario.py",
                 "compass_rl/modules/__init__.py", "compass_rl/expert.py"):
        assert path in names
    assert not any(n.startswith(("envs/", "modules/", "tests/")) for n in names)


def test_readme_quick_start_is_two_make_targets():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## Two commands\n.*?```(?:bash)?\n(.*?)```", readme, re.S).group(1)
    commands = [line.split("#")[0].strip() for line in block.splitlines() if line.strip()]
    assert commands == ["make demo", "make train"]
    makefile = (ROOT / "Makefile").read_text()
    assert all(re.search(rf"^{t}:", makefile, re.M) for t in ("demo", "train", "test"))
    assert "bash" in (ROOT / ".ci" / "run").read_text() and "make test" in (ROOT / ".ci" / "run").read_text()


@pytest.mark.slow
def test_readme_fly_command_at_1024(tmp_path):
    """The README's own example, run by the shell verbatim (plus an output folder)."""
    readme = (ROOT / "README.md").read_text()
    line = next(l for l in readme.splitlines()
                if l.startswith("python recipes/fly.py policy=expert n_agents=1024"))
    command = f"{shlex.quote(sys.executable)} {line[len('python '):]} progress=false out_dir={tmp_path}"
    proc = subprocess.run(["bash", "-c", command], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["n_agents"] == 1024 and summary["fragments"] == 1
    simulated = summary["duration"]  # simulated flight length, not wall-clock
    assert summary["heading_error_deg"] < 0.5
    assert simulated == 30.0


def test_normal_install_imports_from_site_packages(tmp_path):
    target = tmp_path / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", str(ROOT), "--no-deps",
                           "--no-build-isolation", "-q", "--target", str(target)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    code = ("import compass_rl.envs, compass_rl.modules; from compass_rl.envs import make_env; "
            "print(compass_rl.envs.__file__)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120, env={"PYTHONPATH": str(target), "PATH": ""})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().startswith(str(target))


def test_lm_latent_benchmark_runs_on_tiny():
    proc = _run(["benchmarks/lm_latent.py", "--engine", "tiny", "--robots", "8", "--prefix",
                 "240", "--shared", "2", "--repeats", "1", "--dtypes", "float32,bfloat16,int8",
                 "--goal-tokens", "3", "--deep-goal"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert re.fullmatch(r"latent_update_speedup_vs_full_forward=\d+\.\d", lines[-10])
    assert re.fullmatch(r"latent_update_bfloat16_speedup_vs_float32=\d+\.\d+", lines[-9])
    assert re.fullmatch(r"latent_update_int8_speedup_vs_float32=\d+\.\d+", lines[-8])
    for line, dtype in zip(lines[-7:-4], ("float32", "bfloat16", "int8")):
        assert re.fullmatch(rf"latent_update_{dtype}_matmul_fraction=\d+\.\d+", line)
    assert re.fullmatch(r"latent_update_goal_tokens_3_cost_vs_1=\d+\.\d+", lines[-4])
    assert re.fullmatch(r"latent_update_deep_goal_cost_vs_paper=\d+\.\d+", lines[-3])
    assert re.fullmatch(r"latent_update_deep_goal_train_cost_vs_paper=\d+\.\d+", lines[-2])
    assert re.fullmatch(r"latent_update_at_rest_train_speedup_vs_two_token=\d+\.\d+", lines[-1])
    assert "cached 4-token update (3 goal tokens), fwd + bwd" in proc.stdout
    assert "| cached 2-token update, fwd + bwd |" in proc.stdout and "| n/a |" in proc.stdout
    assert "4.0× smaller" in proc.stdout  # 8 robots on 2 programs, deduplicated


def test_fleet_sizes_benchmark_runs_on_tiny():
    proc = _run(["benchmarks/fleet_sizes.py", "--engine", "tiny", "--sizes", "256", "320",
                 "--repeats", "1", "--threads", "1", "--dtypes", "float32,int8"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert re.fullmatch(r"fleet_sizes_dynamic_speedup_vs_eager=\d+\.\d+", lines[-2])
    assert re.fullmatch(r"fleet_sizes_dynamic_speedup_vs_static=\d+\.\d+", lines[-1])
    assert re.fullmatch(r"fleet_sizes_int8_speedup_vs_float32=\d+\.\d+", lines[-3])
    for dtype in ("float32", "int8"):
        assert_fraction(proc.stdout, f"fleet_sizes_{dtype}_matmul_fraction")
        assert any(line.startswith(f"{dtype} static: ") for line in lines)
    int8_row = next(line for line in lines if line.startswith("| int8 | 320 |"))
    cosine = float(int8_row.strip("|").split("|")[-1].split("/")[0])
    assert 0.9 < cosine <= 1.0  # the int8 z against float32's
    bad = _run(["benchmarks/fleet_sizes.py", "--engine", "tiny", "--sizes", "64"])
    assert bad.returncode != 0 and "--sizes must be >= 256 robots" in bad.stderr


def test_trace_sampling_benchmark_runs_on_tiny():
    proc = _run(["benchmarks/trace_sampling.py", "--engine", "tiny", "--prompts", "8", "--alone",
                 "2", "--batch", "4", "--tokens", "4", "--dtypes", "float32,int8"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert re.fullmatch(r"trace_sampling_mixed_speedup_vs_one_prompt=\d+\.\d+", lines[-1])
    assert re.fullmatch(r"trace_sampling_int8_mixed_speedup_vs_float32=\d+\.\d+", lines[-2])
    for dtype in ("float32", "int8"):
        for run in ("one_prompt", "mixed"):
            assert_fraction(proc.stdout, f"trace_sampling_{dtype}_{run}_matmul_fraction")
    assert re.search(r"^\| traces equal to float32's .* \| 8 of 8 / 100% \| \d of 8 / \d+% \|$",
                     proc.stdout, re.M)
    assert "| sampling step, 4 rows: on the top-k candidates |" in proc.stdout
    bad = _run(["benchmarks/trace_sampling.py", "--engine", "tiny", "--prompts", "2", "--alone",
                "2"])
    assert bad.returncode != 0 and "--alone < --prompts" in bad.stderr


def test_train_throughput_benchmark_runs_on_tiny():
    proc = _run(["benchmarks/train_throughput.py", "--engine", "tiny", "--robots", "4",
                 "--updates", "1", "--dtypes", "float32,bfloat16"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert re.fullmatch(r"train_updates_bf16_speedup_vs_fp32=\d+\.\d+", lines[-1])
    for stage in ("oracle", "language", "loop"):
        for dtype in ("float32", "bfloat16"):
            assert_fraction(proc.stdout, f"train_updates_{stage}_{dtype}_matmul_fraction")
    assert sum("achieved fraction of this CPU's matmul rate" in line for line in lines) == 3


def test_language_probe_benchmark_runs_on_tiny():
    proc = _run(["benchmarks/language_probe.py", "--engine", "tiny", "--per-class", "8",
                 "--test-per-class", "2", "--ridge", "10"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    last = proc.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"probe_best_misread=[01]\.\d{3}", last)
    assert "12 moving test prompts of 7 classes" in proc.stdout
    assert "| numeric |" in proc.stdout and "numeric bearing as a number (8 training" in proc.stdout


def test_reader_probe_benchmark_runs_on_tiny():
    proc = _run(["benchmarks/reader_probe.py", "--engine", "tiny", "--per-class", "4", "8",
                 "--steps", "3", "--curve", "2", "--test-per-class", "2",
                 "--set", "model.reader.hidden=24"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert re.fullmatch(r"reader_probe_misread_numeric_8_vs_4=(\d+\.\d\d|nan)", lines[-1])
    rows = [line.split(" |")[0] for line in lines if line.startswith("| step") or
            re.match(r"\| \d+ \|", line)]
    assert rows == ["| step 2", "| 4", "| step 2", "| 8"]
    blank = lines.index("")
    assert all(line.count("|") == lines[1].count("|") for line in lines[3:blank])
    assert "3 pretraining steps" in lines[0] and "14 test prompts" in lines[0]
    assert "reader hidden 24," in lines[0] and lines[-2].startswith("peak RSS")
    # the varied class by template: trained templates, then the two held-out ones
    by_template = lines[blank + 1:-2]
    assert by_template[0] == "| numeric template | held out | 4 prompts | 8 prompts |"
    held = [line.split(" | ")[1] for line in by_template[2:]]
    assert held.count("yes") == 2 and held == sorted(held)
    assert "| go on bearing {s} | yes |" in proc.stdout


def test_reader_probe_lists_the_misread_prompts():
    proc = _run(["benchmarks/reader_probe.py", "--engine", "tiny", "--per-class", "4",
                 "--steps", "2", "--test-per-class", "2", "--set", "model.reader.hidden=24",
                 "--list-misread"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("misread test prompts"))
    count = int(lines[start].rsplit("(", 1)[1].rstrip(")"))
    assert lines[start + 1] == "| class | prompt | held-out template | commanded | read |"
    rows = lines[start + 3:start + 3 + count]
    assert 0 < count <= 12 and all(re.fullmatch(r"\| \w+ \| .+ \| (yes|no) \| [\d.]+° \| "
                                                r"[\d.-]+° \|", row) for row in rows)


def test_reader_probe_fit_seeds_rerun_the_fit_on_the_same_prompts():
    """A run per fit seed; the recipe's seed reproduces the single run, another seed fits
    the same prompts from other weights, and the spread line gives each seed's share."""
    args = ["benchmarks/reader_probe.py", "--engine", "tiny", "--per-class", "4", "--steps", "3",
            "--test-per-class", "2", "--set", "model.reader.hidden=24"]
    single, seeds = _run(args), _run(args + ["--fit-seeds", "0", "5"])
    assert single.returncode == 0 and seeds.returncode == 0, seeds.stderr[-2000:]

    def rows(proc):  # each run's row without its wall time
        return {line.split(" | ")[0]: line.rsplit(" | ", 1)[0]
                for line in proc.stdout.splitlines() if re.match(r"\| \d+( \||, fit seed)", line)}
    one, two = rows(single), rows(seeds)
    assert list(two) == ["| 4, fit seed 0", "| 4, fit seed 5"]
    assert two["| 4, fit seed 0"].split(" | ")[1:] == one["| 4"].split(" | ")[1:]
    assert two["| 4, fit seed 5"].split(" | ")[-1] != two["| 4, fit seed 0"].split(" | ")[-1]
    lines = seeds.stdout.strip().splitlines()
    spread = re.fullmatch(r"all moving misread over fit seeds, 4 prompts: \d+%, \d+% \(range "
                          r"\d+ points\); misread by every fit (\d+), by some fit (\d+) of 12",
                          lines[-4])
    assert spread and int(spread[1]) <= int(spread[2]) <= 12, lines[-4]
    mean_row = lines[-3].split(" | ")
    assert mean_row[0] == "| 4 prompts, mean of 2 fits" and len(mean_row) == len(one["| 4"]
                                                                                  .split(" | ")) + 1
    assert re.fullmatch(r"reader_probe_misread_all_max_vs_min_over_2_fit_seeds=(\d+\.\d\d|nan)",
                        lines[-2])
    assert re.fullmatch(r"reader_probe_misread_all_mean_of_2_fits_vs_fit_seed_0=(\d+\.\d\d|nan)",
                        lines[-1])
    refused = _run(args + ["--fit-seeds", "1", "1"])
    assert refused.returncode != 0
    assert refused.stderr.strip().splitlines()[-1] == "--fit-seeds 1 1: give each seed once"


@pytest.mark.parametrize("item", ["train.reader_hiden=24", "model.reader.hidden=wide", "train"])
def test_reader_probe_refuses_a_bad_override_in_one_line(item):
    proc = _run(["benchmarks/reader_probe.py", "--engine", "tiny", "--set", item])
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode != 0 and last.startswith(f"--set {item}:"), proc.stderr[-2000:]


def test_probe_head_reads_a_linear_heading_and_not_noise():
    """The probe's ridge head recovers headings that the state carries linearly, and does
    not from states that carry none."""
    import numpy as np

    from compass_rl.evaluation.engine_table import bearing_head_error

    gen = torch.Generator().manual_seed(0)
    train_h, test_h = [float(h) for h in range(0, 360, 3)], [float(h) for h in range(1, 360, 7)]

    def states(headings, signal: float):
        rad = torch.tensor(np.radians(headings), dtype=torch.float32)
        noise = torch.randn(len(headings), 16, generator=gen)
        noise[:, :2] += signal * torch.stack([rad.cos(), rad.sin()], 1)
        return noise

    readable = bearing_head_error(states(train_h, 20.0), train_h, states(test_h, 20.0), test_h)
    noise = bearing_head_error(states(train_h, 0.0), train_h, states(test_h, 0.0), test_h)
    assert np.median(readable) < 5.0
    assert np.median(noise) > 45.0


def test_number_line_head_reads_a_bearing_carried_as_a_number_and_not_noise():
    """The number-line head recovers a bearing the state carries as a linear magnitude
    (where a (cos, sin) head cannot, the map being periodic), and not from noise."""
    import numpy as np

    from compass_rl.evaluation.engine_table import bearing_head_error, number_line_error

    gen = torch.Generator().manual_seed(0)
    train_h, test_h = [h / 2 for h in range(0, 720, 5)], [h / 2 for h in range(3, 720, 11)]

    def states(headings, signal: float):
        noise = torch.randn(len(headings), 16, generator=gen)
        noise[:, 0] += signal * torch.tensor(headings) / 360.0
        return noise

    line = number_line_error(states(train_h, 200.0), train_h, states(test_h, 200.0), test_h)
    noise = number_line_error(states(train_h, 0.0), train_h, states(test_h, 0.0), test_h)
    periodic = bearing_head_error(states(train_h, 200.0), train_h, states(test_h, 200.0), test_h)
    assert np.median(line) < 5.0
    assert np.median(noise) > 45.0 and np.median(periodic) > 10.0


def test_readme_python_blocks_run(tmp_path):
    """Every ```python block of the README and of docs/ runs as written, each on its own
    (docs/extending.md's build on each other: tests/test_extending.py runs them in order)."""
    readme = "\n".join(p.read_text() for p in MANUAL if p.name != "extending.md")
    blocks = re.findall(r"```python\n(.*?)```", readme, re.S)
    assert len(blocks) >= 2
    for block in blocks:
        block = block.replace("duration=40", "duration=2")  # the env example: a short flight
        proc = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, capture_output=True,
                              text=True, timeout=600)
        assert proc.returncode == 0, f"{block}\n{proc.stderr[-2000:]}"


def test_readme_trace_commands_run(tmp_path):
    readme = manual_text()
    lines = [l for l in readme.splitlines() if l.startswith(("python recipes/generate_traces.py",
                                                             "python -m compass_rl.language.traces"))]
    assert len(lines) == 3
    # The same commands on the tiny engine, a short trace and a temporary store.
    store = tmp_path / "store"
    gen = lines[0].replace("engine=smollm2", "engine=tiny") + \
        f" sampling.max_new_tokens=8 progress=false traces_dir={store}"
    outputs = []
    for line in (gen, *(l.replace("outputs/traces/smollm2", str(store)) for l in lines[1:])):
        proc = subprocess.run(["bash", "-c", f"{shlex.quote(sys.executable)} {line[len('python '):]}"],
                              cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"{line}\n{proc.stderr[-2000:]}"
        outputs.append(proc.stdout)
    assert json.loads(outputs[0].splitlines()[-1])["sampled"] == 7 * 4 * 8  # classes x prompts x k
    assert "28 entries" in outputs[1]


@pytest.mark.parametrize("dtypes", ["float32,bfloat16", "float32"])
def test_mast_scaling_benchmark_runs_small(dtypes):
    proc = _run(["benchmarks/mast_scaling.py", "--sizes", "64", "300", "--repeats", "1",
                 "--dtypes", dtypes])
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    low = "bfloat16" in dtypes
    for path in ("dense", "sparse", "block"):
        for dtype in dtypes.split(",") if path != "dense" else ["float32"]:
            assert_fraction(proc.stdout, f"mast_{path}_N300_{dtype}_matmul_fraction")
    assert re.fullmatch(r"mast_block_N300_peak_mib=\d+\.\d", lines[-4 if low else -2])
    assert re.fullmatch(r"mast_block_N300_speedup_vs_sparse=\d+\.\d+", lines[-3 if low else -1])
    if low:
        assert re.fullmatch(r"mast_sparse_N300_bf16_speedup_vs_fp32=\d+\.\d+", lines[-2])
        assert re.fullmatch(r"mast_block_N300_bf16_speedup_vs_fp32=\d+\.\d+", lines[-1])
    # the paths agree: the max abs difference column (float32) is at float32 rounding
    row = next(line for line in lines if line.startswith("| 300 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[9]) < 1e-4
    assert all(float(f.strip(" %")) > 0 for f in cells[10].split("/"))  # matmul fractions
    assert (cells[11] == "-") is not low  # the bf16 columns


def test_readme_is_a_short_manual_and_links_every_docs_page():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 150
    for page in sorted((ROOT / "docs").glob("*.md")):
        assert f"(docs/{page.name})" in readme, page.name


def test_manual_speaks_of_the_product_not_its_history():
    history = re.compile(r"\b(earlier|today'?s?|used to|the old|no longer|work items?|"
                         r"previous (run|demo|session)s?)\b", re.I)
    for path in MANUAL:
        for k, line in enumerate(path.read_text().splitlines(), 1):
            assert not history.search(line), f"{path.name}:{k}: {line.strip()}"


def test_fly_animate_writes_a_gif_of_the_flight(tmp_path):
    proc = subprocess.run([sys.executable, "recipes/fly.py", "policy=expert", "n_agents=8",
                           "duration=2", "animate=true", "progress=false", f"out_dir={tmp_path}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    from PIL import Image

    with Image.open(tmp_path / "flight.gif") as gif:
        assert gif.n_frames == 11  # 21 states, one frame per 2
        assert gif.size[0] > 300
