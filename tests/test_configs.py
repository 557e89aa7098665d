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
    assert list(cfg.env.team_sizes) == [32, 64] and cfg.policy.name == "mast"
    assert cfg.expert.name == "paper"
    assert len(cfg.data.classes) == 7 and cfg.data.prompts_per_class is None


@pytest.mark.parametrize("group, choices", [("engine", {"tiny", "smollm2", "gemma3-270m",
                                                         "qwen3-0.6b", "qwen3-1.7b", "qwen3-4b",
                                                         "hf"}),
                                            ("policy", set(BACKBONES)),
                                            ("expert", set(EXPERTS))])
def test_config_groups_offer_the_registered_choices(group, choices):
    folder = SHARED / group if (SHARED / group).is_dir() else CONFIG / group
    assert {p.stem for p in folder.glob("*.yaml")} == choices
    for choice in choices:
        with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
            cfg = compose(config_name="dagger_bc", overrides=[f"{group}={choice}"])
        assert cfg[group].name == choice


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
    """policy.r_c and the neighbour expert's radius follow env.r_c."""
    with initialize_config_dir(config_dir=str(CONFIG), version_base="1.3"):
        for policy in ("mast", "gnn", "mlp"):
            cfg = compose(config_name="dagger_bc", overrides=[f"policy={policy}", "env.r_c=6"])
            assert cfg.policy.r_c == 6 and cfg.expert.local_radius == 6
        cfg = compose(config_name="dagger_bc", overrides=["policy=nocomm", "env.r_c=6"])
        assert cfg.policy.r_c == 0  # the ablation's radius is its own


@pytest.mark.parametrize("preset", ["tiny", "paper"])
def test_scale_presets_override_the_cpu_sizes(preset):
    """A preset names only what differs from cpu.yaml, and composes to the same keys."""
    text = (CONFIG / "evaluate" / "scale" / f"{preset}.yaml").read_text()
    assert "  - cpu\n" in text
    with initialize_config_dir(config_dir=str(CONFIG / "evaluate"), version_base="1.3"):
        cpu = compose(config_name="evaluate", overrides=["scale=cpu"]).scale
        other = compose(config_name="evaluate", overrides=[f"scale={preset}"]).scale
    assert {k: set(v) for k, v in cpu.items()} == {k: set(v) for k, v in other.items()}
