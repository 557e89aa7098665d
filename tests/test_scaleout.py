"""Scale-out: torchrl multi-process DAgger collection and the recipe under torchrun DDP."""

import dataclasses
import json
import pickle
import re
import sys
from pathlib import Path

import pytest
import torch
from conftest import manual_text
from recipe_runs import ONE_RUN, recipe_args, run

from compass_rl import keys
from compass_rl.config import EnvConfig, ExpertConfig, FeedbackConfig, ModelConfig, ReaderConfig
from compass_rl.language.corpus import build_corpus
from compass_rl.training.dagger import MultiProcessDAggerCollector, make_buffer
from compass_rl.config import command_for
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.envs import make_env
from compass_rl.evaluation.flight import make_expert
from compass_rl.language.draws import draw_prompts
from compass_rl.policies import PolicySpec, build_policy
from compass_rl.modules.reasoner import LMReasoner
from compass_rl.modules.registry import backbone_config


@pytest.fixture(scope="module")
def prompts():
    return draw_prompts(build_corpus(0), classes=["plain", "hold"], split="train", per_class=2,
                        seed=0)


def test_command_pool_draws_per_fleet_and_episode_reproducibly(prompts):
    def draws(batch_size, seed):
        env = make_env(config=EnvConfig(n_agents=4, batch_size=batch_size, seed=seed),
                       schedule=command_for(prompts[0]))
        env.set_command_pool([command_for(p) for p in prompts])
        return [env.reset()[keys.PROMPT_INDEX][:, 0].tolist() for _ in range(6)]

    a, b = draws(3, seed=0), draws(1, seed=0)
    assert [r[0] for r in a] == [r[0] for r in b]  # fleet 0's draws do not depend on the batch
    assert len({i for r in a for i in r}) > 1  # the fleets fly several prompts
    assert draws(3, seed=1) != a
    env = make_env(config=EnvConfig(n_agents=4, batch_size=2), schedule=command_for(prompts[0]))
    with pytest.raises(TypeError, match="CommandSchedule"):
        env.set_command_pool([])


@pytest.mark.slow
def test_two_worker_collector_fills_whole_relabelled_episodes(prompts, tmp_path):
    tiny = make_engine(engine_config("tiny"))
    programs = [tiny.prompt_ids(p.text) + [65 + k] for p in prompts for k in range(2)]
    rows = {p.index: [2 * i, 2 * i + 1] for i, p in enumerate(prompts)}
    policy = build_policy(
        PolicySpec(
            stage="loop",
            backbone=backbone_config("mlp", {"hidden": 32, "layers": 2}),
            model=ModelConfig(
                feedback=FeedbackConfig(hidden=16, rest=""), reader=ReaderConfig(anchors=0)
            ),
        ),
        obs_dim=5,
        engine=tiny,
        programs=programs,
        rows=rows,
    )
    config = EnvConfig(n_agents=8, batch_size=2, seed=0)
    expert = make_expert(config=ExpertConfig(), env_config=config, relabel=True)
    buffer = make_buffer(capacity=1000, slice_steps=10, batch_slices=2, scratch_dir=tmp_path)
    steps = 20
    collector = MultiProcessDAggerCollector(config=config, workers=2, learner=policy,
                                            expert=expert, buffer=buffer, prompts=prompts,
                                            episode_steps=steps, store_feedback=True, seed=0)
    try:
        mixed = collector.collect(beta=0.5)
        alone = collector.collect(beta=0.0)
    finally:
        collector.shutdown()
    assert mixed["fleet_steps"] == alone["fleet_steps"] == 2 * 2 * steps
    assert 0.3 < mixed["learner_share"] < 0.7 and alone["learner_share"] == 1.0
    data = buffer[:]
    # Every (worker, fleet) episode is one trajectory of times 0, 0.1, ..., 1.9 s.
    traj = data["traj_id"].reshape(-1, steps)
    assert sorted(traj[:, 0].tolist()) == list(range(8)) and (traj == traj[:, :1]).all()
    times = data[keys.TIME].reshape(-1, steps)
    assert torch.allclose(times, (torch.arange(steps) * 0.1).expand_as(times), atol=1e-5)
    # The expert's label is its action on the stored (visited) state.
    relabelled = expert(data.clone().exclude((keys.AGENTS, "expert_action")))
    assert torch.allclose(relabelled[keys.EXPERT_ACTION], data[keys.EXPERT_ACTION], atol=1e-6)
    # The recurrent state survives the collector: f = 0 only at an episode's start, psi(pi)
    # from the first refresh (t = 1 s) on.
    f = data[keys.FEEDBACK].reshape(-1, steps, 8, data[keys.FEEDBACK].shape[-1]).abs().sum((-1, -2))
    assert (f[:, :10] == 0).all() and (f[:, 10:] > 0).all()
    assert set(data[keys.PROMPT_INDEX].unique().tolist()) <= {p.index for p in prompts}


def test_a_deep_goal_reasoner_pickles_for_collector_workers(prompts):
    """Collector workers get the policy by pickling: the deep goal's layer hooks must travel
    (the released model config's g, ``model.goal.deep=true``)."""
    tiny = make_engine(dataclasses.replace(engine_config("tiny"), dtype="float32"))
    reasoner = LMReasoner(engine=tiny, deep_goal=True)
    reasoner.set_programs([tiny.prompt_ids(p.text) for p in prompts])
    with torch.no_grad():
        reasoner.goal_layers.normal_(generator=torch.Generator().manual_seed(5))
    copy = pickle.loads(pickle.dumps(reasoner))
    rest, index = torch.zeros(tiny.hidden_size), torch.tensor([3, 0, 1, 1])
    assert torch.equal(copy.step_at_rest(rest, index), reasoner.step_at_rest(rest, index))


def test_collection_workers_benchmark_prints_a_rate_per_worker_count():
    proc = run([sys.executable, "benchmarks/collection_workers.py", "--workers", "0", "1",
                "--robots", "8", "--fleets", "1", "--episode-seconds", "1", "--rounds", "1",
                "--prompts-per-class", "1", "--threads", "1"], timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout
    assert "| stage | workers W | fleet-steps per round |" in out
    assert "| oracle | 0 (in process) | 10 |" in out and "| oracle | 1 (1 process) | 10 |" in out
    for w in (0, 1):
        rate = re.search(rf"^collection_workers_{w}_fleet_steps_per_s=(\S+)$", out, re.M)
        assert rate and float(rate.group(1)) > 0, out
    assert re.search(r"^collection_workers_1_speedup_vs_0=\d", out, re.M)


@pytest.mark.slow
def test_readme_scale_out_commands_run(tmp_path):
    """README "Scaling out", verbatim but on the tiny engine, small and short; the
    multi-worker run then resumes from its checkpoint."""
    readme = manual_text()
    block = re.search(r"## Scaling out.*?```bash\n(.*?)```", readme, re.S).group(1)
    lines = [line.split() for line in block.splitlines() if line.strip()]
    assert [line[0] for line in lines] == ["python", "torchrun"]
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    small = [a for a in recipe_args("X", tmp_path / "traces")[2:] if a not in ("out_dir=X", ONE_RUN)]
    for line in lines:
        line = [a.replace("outputs/", f"{tmp_path}/") for a in line]
        cmd = [sys.executable if line[0] == "python" else torchrun, *line[1:], *small,
               "train.epochs=1"]
        proc = run(cmd)
        assert proc.returncode == 0, f"{line}\n{proc.stderr[-3000:]}"
        assert json.loads(proc.stdout.strip().splitlines()[-1])["stage"] == "oracle"
    workers_run = [a.replace("outputs/", f"{tmp_path}/") for a in lines[0][1:]]
    resumed = run([sys.executable, *workers_run, *small, "train.epochs=2", "resume=true"])
    assert resumed.returncode == 0 and "resumed" in resumed.stderr, resumed.stderr[-3000:]


@pytest.mark.slow
def test_recipe_under_torchrun_ddp_with_two_gloo_processes(tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    args = recipe_args(tmp_path / "run", tmp_path / "traces", "stage=loop", "backbone=mlp",
                       "train.epochs=2")
    proc = run([str(torchrun), "--standalone", "--nproc_per_node=2", *args[1:]])
    assert proc.returncode == 0, proc.stderr[-4000:]
    sums = dict(re.findall(r"rank (\d)/2: parameter sum (\S+)", proc.stderr))
    assert set(sums) == {"0", "1"} and sums["0"] == sums["1"], proc.stderr[-2000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])  # rank 0 alone reports
    assert summary["stage"] == "loop" and proc.stdout.count('"stage"') == 1
    ckpt_dir = tmp_path / "run" / "checkpoints"
    assert (ckpt_dir / "last.pt").is_file()
    assert sorted(p.name for p in next(ckpt_dir.glob("buffer-*")).iterdir()) == ["rank0", "rank1"]
    # resume under torchrun picks every rank's own buffers and RNG state back up
    more = run([str(torchrun), "--standalone", "--nproc_per_node=2", *recipe_args(
        tmp_path / "run", tmp_path / "traces", "stage=loop", "backbone=mlp", "train.epochs=3",
        "resume=true")[1:]])
    assert more.returncode == 0, more.stderr[-4000:]
    assert "resumed" in more.stderr
