"""Recipe configs: every key commented; the paper-scale config composes as the paper says."""

import re
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from compass_rl.config import ExpertConfig
from compass_rl.expert import EXPERTS
from compass_rl.config import dataclass_from_mapping
from compass_rl.modules import BACKBONES

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "recipes" / "config"
#: The config groups every recipe shares (hydra search path pkg://compass_rl.conf).
SHARED = ROOT / "compass_rl" / "conf"
YAMLS = sorted([*CONFIG.rglob("*.yaml"), *SHARED.rglob("*.yaml")])


@pytest.mark.parametrize("path", YAMLS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_yaml_key_has_a_comment_above(path):
    lines = path.read_text().splitlines()
    for k, line in enumerate(lines):
        # Every key with a value; section headers ("env:") group commented keys.
        if re.match(r"^\s*[A-Za-z_][\w-]*:\s*\S", line) and not line.strip().startswith("#"):
            above = lines[k - 1].strip() if k else ""
            assert above.startswith("#"), f"{path.name}:{k + 1} {line.strip()!r} has no comment"


def test_paper_scale_config_composes():
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        cfg = compose(config_name="dagger_bc_paper")
    assert (cfg.engine.name, cfg.engine.ell, cfg.traces.k, cfg.traces.sampling.max_new_tokens,
            cfg.train.epochs, cfg.train.lr, cfg.stage) == ("qwen3-1.7b", 27, 64, 160, 200, 1e-4,
                                                           "loop")
    assert list(cfg.env.team_sizes) == [32, 64] and cfg.backbone.name == "mast"
    assert cfg.expert.name == "paper"
    assert len(cfg.data.classes) == 7 and cfg.data.prompts_per_class is None


@pytest.mark.parametrize("override, message", [
    ("model.goal.tokens=0", "model.goal.tokens=0 is invalid: model.goal.tokens must be a whole"),
    ("model.context=sideways", "model.context='sideways' is invalid"),
    ("model.reader.anchors=-1", "model.reader.anchors=-1 is invalid"),
    ("pretrain.lr=-1", "pretrain.lr=-1 must be a learning rate of at least 0"),
    ("eval.seed=-1", "eval.seed=-1 must be a whole number of at least 0, or null"),
    ("eval.final_duration=-1", "eval.final_duration=-1 is invalid: give a finite number >= 0 [s]"),
    ("loss.reader_kl_weight=-1", "loss.reader_kl_weight=-1 must be a number >= 0"),
    ("train.backbone_lr=-1e-4", "train.backbone_lr=-0.0001 must be a learning rate of at least 0"),
    ("train.goal_lr=-1e-4", "train.goal_lr=-0.0001 must be a learning rate of at least 0"),
    ("train.lr=fast", "train.lr=fast must be a learning rate"),
    ("loss.replay_z=true", "use it with backbone=language_only and loss.aux_weight=0 (got "
                            "backbone=mast")])
def test_run_config_refuses_a_bad_reasoner_setting_in_one_line(override, message):
    from compass_rl.errors import ConfigError
    from compass_rl.modules.policy import STAGES
    from compass_rl.training.runs import check_run_config

    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        cfg = compose(config_name="dagger_bc", overrides=["stage=language", override])
    with pytest.raises(ConfigError, match=re.escape(message)):
        check_run_config(cfg, stages=STAGES)


@pytest.mark.parametrize("group, choices", [("engine", {"tiny", "smollm2", "gemma3-270m",
                                                         "qwen3-0.6b", "qwen3-1.7b", "qwen3-4b",
                                                         "hf"}),
                                            ("backbone", set(BACKBONES)),
                                            ("model", {"compass", "paper"}),
                                            ("traces", {"cue", "paper"}),
                                            ("expert", set(EXPERTS))])
def test_config_groups_offer_the_registered_choices(group, choices):
    folder = SHARED / group if (SHARED / group).is_dir() else CONFIG / group
    assert {p.stem for p in folder.glob("*.yaml")} == choices
    for choice in choices:
        with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
            cfg = compose(config_name="dagger_bc", overrides=[f"{group}={choice}"])
        assert cfg[group].get("name", choice) == choice  # model, traces: no label


@pytest.mark.parametrize("name", sorted(EXPERTS))
def test_expert_yaml_holds_the_registered_gains(name):
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        cfg = compose(config_name="dagger_bc", overrides=[f"expert={name}"])
    gains = {k: v for k, v in cfg.expert.items() if k != "name"}
    assert dataclass_from_mapping(ExpertConfig, gains) == EXPERTS[name]


@pytest.mark.parametrize("config_dir, name", [(CONFIG, "dagger_bc"), (CONFIG / "flight", "fly"),
                                              (CONFIG / "evaluate", "evaluate")])
@pytest.mark.parametrize("expert", sorted(EXPERTS))
def test_every_recipe_takes_the_expert_group(config_dir, name, expert):
    with initialize_config_dir(config_dir=str(config_dir), version_base="1.3"):
        cfg = compose(config_name=name, overrides=[f"expert={expert}"])
    gains = {k: v for k, v in cfg.expert.items() if k != "name"}
    assert dataclass_from_mapping(ExpertConfig, gains) == EXPERTS[expert]


def test_the_communication_radius_has_one_source():
    """r_c's value is written in one yaml (the env's physics, shared by training and the
    flight recipes); backbone.r_c and the neighbour expert's radius follow env.r_c."""
    written = [p for root in (CONFIG, SHARED) for p in root.rglob("*.yaml")
               if re.search(r"^\s*r_c:\s*[1-9]", p.read_text(), re.M)]  # 0: the ablations'
    assert [p.name for p in written] == ["physics.yaml"]
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        for backbone in ("mast", "gnn", "mlp"):
            cfg = compose(config_name="dagger_bc", overrides=[f"backbone={backbone}", "env.r_c=6"])
            assert cfg.backbone.r_c == 6 and cfg.expert.local_radius == 6
        cfg = compose(config_name="dagger_bc", overrides=["backbone=nocomm", "env.r_c=6"])
        assert cfg.backbone.r_c == 0  # the ablation's radius is its own


@pytest.mark.parametrize("preset", ["tiny", "paper"])
def test_scale_presets_override_the_cpu_sizes(preset):
    """A preset names only what differs from cpu.yaml, and composes to the same keys."""
    text = (CONFIG / "evaluate" / "scale" / f"{preset}.yaml").read_text()
    assert "  - cpu\n" in text
    with initialize_config_dir(config_dir=str(CONFIG / "evaluate"), version_base="1.3"):
        cpu = compose(config_name="evaluate", overrides=["scale=cpu"]).scale
        other = compose(config_name="evaluate", overrides=[f"scale={preset}"]).scale
    assert {k: set(v) for k, v in cpu.items()} == {k: set(v) for k, v in other.items()}


@pytest.mark.parametrize("override, key", [
    ("backbone.heads=eight", "heads"),            # a string where the schema holds an int
    ("engine.num_layers=2.5", "num_layers"),
    ("expert.k_align=strong", "k_align"),
])
def test_structured_configs_refuse_a_wrong_type_when_composed(override, key):
    """The engine, policy and expert groups are typed by their dataclasses' schemas
    (compass_rl.conf.schemas), so a bad value stops at composition."""
    from hydra.errors import ConfigCompositionException

    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        with pytest.raises(ConfigCompositionException, match=key):
            compose(config_name="dagger_bc", overrides=[override])
        cfg = compose(config_name="dagger_bc", overrides=["backbone.heads=4"])
    assert cfg.backbone.heads == 4


def test_a_group_yaml_with_a_misspelt_key_is_refused(tmp_path):
    import shutil

    config = tmp_path / "config"
    shutil.copytree(CONFIG, config)
    mast = config / "backbone" / "mast.yaml"
    mast.write_text(mast.read_text().replace("heads: 8", "haeds: 8"))
    with initialize_config_dir(config_dir=str(config), version_base="1.3"):
        with pytest.raises(Exception, match="Key 'haeds' not in 'MastConfigSchema'"):
            compose(config_name="dagger_bc")


def _manual_commands() -> list[tuple[str, str, list[str]]]:
    """Every recipe command in a bash block of README.md and docs/: (page, recipe, args)."""
    import shlex

    from conftest import MANUAL

    found = []
    for page in MANUAL:
        if page.name == "extending.md":  # its commands use the groups it adds (test_extending)
            continue
        for block in re.findall(r"```(?:bash|sh)\n(.*?)```", page.read_text(), re.S):
            for line in block.replace("\\\n", " ").splitlines():
                line = line.split("  #")[0].strip()
                match = re.search(r"(?:^|\s)(recipes/\w+\.py)(.*)$", line)
                if match and line.startswith(("python ", "torchrun ")):
                    found.append((page.name, match.group(1), shlex.split(match.group(2))))
    return found


@pytest.mark.parametrize("page, recipe, args", _manual_commands(),
                         ids=lambda v: v if isinstance(v, str) else None)
def test_every_command_in_the_manual_composes(page, recipe, args):
    """Each recipe line the manual shows names keys, groups and types its config has (the
    runs themselves are exercised by the recipe tests)."""
    source = (ROOT / recipe).read_text()
    path = re.search(r'config_path="([^"]+)"', source).group(1)
    name = re.search(r'config_name="([^"]+)"', source).group(1)
    # placeholders such as llm.model=<id> stand for the user's value
    overrides = [re.sub(r"<[^>]+>", "x", a) for a in args if "=" in a and not a.startswith("-")]
    if "--config-name" in args:
        name = args[args.index("--config-name") + 1]
    with initialize_config_dir(config_dir=str((ROOT / recipe).parent / path), version_base="1.3"):
        cfg = compose(config_name=name, overrides=overrides)
    assert cfg is not None, f"{page}: {recipe} {' '.join(args)}"


def compose_recipe(*overrides):
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        return compose(config_name="dagger_bc", overrides=list(overrides))


def test_the_base_config_is_short_and_train_holds_only_training_settings():
    """``base/dagger_bc.yaml`` sets at most 50 settings, 10 of them under ``train``; the
    model, backbone, engine, programs, physics and expert come from their groups."""
    import yaml

    def leaves(node):
        return sum(leaves(v) if isinstance(v, dict) and v else 1 for v in node.values())

    base = yaml.safe_load((CONFIG / "base" / "dagger_bc.yaml").read_text())
    settings = {k: v for k, v in base.items() if k not in ("defaults", "hydra")}
    assert leaves(settings) <= 50 and leaves(settings["train"]) <= 10
    assert set(settings["train"]) == {"epochs", "updates_per_epoch", "lr", "backbone_lr",
                                      "goal_lr", "feedback_lr", "weight_decay", "grad_clip"}


@pytest.mark.parametrize("key", ["train.fold_gate=false", "train.reader_schedule=cosine",
                                 "data.prompts_by_class={numeric:960}", "train.deep_goal=true",
                                 "context=command", "policy=gnn"])
def test_a_setting_that_moved_or_went_is_refused_by_name(key):
    """Keys of the removed variants and the model's old places are unknown to the config."""
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException):
        compose_recipe(key)


def test_a_run_drawn_another_way_does_not_resume(tmp_path):
    from compass_rl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from compass_rl.training.runs import run_fingerprint

    fingerprint = run_fingerprint(compose_recipe(), world_size=1)
    older = {k: v for k, v in fingerprint.items() if k != "prompt_draw"}
    path = save_checkpoint(tmp_path / "last.pt", {"fingerprint": older, "epoch": 1,
                                                  "policy": {}, "config": {}})
    with pytest.raises(CheckpointError, match=r"different settings: prompt_draw: None -> 'rose"):
        load_checkpoint(path, fingerprint=fingerprint)
    assert load_checkpoint(path, fingerprint=older)["epoch"] == 1


def test_a_checkpoints_config_rebuilds_its_goal_tokens():
    """Flying a checkpoint builds its policy from the run's config: its goal tokens, and the
    paper's single g for a config without the key."""
    from omegaconf import OmegaConf

    from compass_rl.policies import PolicySpec

    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        cfg = compose(config_name="dagger_bc", overrides=["model.goal.tokens=3"])
    saved = OmegaConf.to_container(cfg, resolve=True)
    assert PolicySpec.from_config(saved).model.goal.tokens == 3
    del saved["model"]["goal"]["tokens"]
    assert PolicySpec.from_config(saved).model.goal.tokens == 1


def test_eval_seed_lets_runs_of_other_seeds_fly_one_seeds_test_flights():
    from compass_rl.evaluation.evaluate import held_out_flights

    def flights(*overrides):
        with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
            cfg = compose(config_name="dagger_bc",
                          overrides=["data.test_prompts_per_class=4", *overrides])
        prompts, env = held_out_flights(cfg)
        return [p.text for p in prompts], env.seed

    seed0 = flights()
    assert flights("seed=1", "eval.seed=0") == seed0
    other_prompts, other_env = flights("seed=1")
    assert other_prompts != seed0[0] and other_env != seed0[1]

