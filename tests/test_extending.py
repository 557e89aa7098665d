"""docs/extending.md runs as written: each section's Python blocks in order, its yaml files
composed by hydra beside the shipped config groups, and the new backbone through the shared
backbone tests."""

import inspect
import re
import shlex
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

import test_backbones
from compass_rl.conf.schemas import register_configs
from compass_rl.expert import EXPERTS, expert_config_from
from compass_rl.modules.registry import BACKBONES, backbone_config

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "extending.md"
#: Where a yaml block's first-line path puts it: the repo folder -> the search path root.
ROOTS = {"recipes/config/": "recipes", "compass_rl/conf/": "conf"}


def _sections() -> dict[str, list[tuple[str, str]]]:
    """``{section title: [(language, code), ...]}`` of the page's fenced blocks."""
    out, title = {}, ""
    for part in re.split(r"^(## .*)$", PAGE.read_text(), flags=re.M):
        if part.startswith("## "):
            title = part[3:].strip()
            continue
        out[title] = re.findall(r"^```(\w+)\n(.*?)^```", part, flags=re.M | re.S)
    return out


def _run_python(section: str, namespace: dict) -> None:
    for lang, code in _sections()[section]:
        if lang == "python":
            exec(compile(code, f"{PAGE}:{section}", "exec"), namespace)  # noqa: S102


def _write_yamls(section: str, tmp_path: Path) -> list[Path]:
    written = []
    for lang, code in _sections()[section]:
        if lang != "yaml":
            continue
        rel = code.splitlines()[0].removeprefix("# ").strip()
        prefix = next(p for p in ROOTS if rel.startswith(p))
        path = tmp_path / ROOTS[prefix] / rel.removeprefix(prefix)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(code)
        written.append(path)
    return written


def _compose_training(tmp_path: Path, *overrides: str):
    """The training recipe's config with the page's groups on the search path."""
    register_configs()  # the schemas of the registry as it is now
    for root in ROOTS.values():
        (tmp_path / root).mkdir(parents=True, exist_ok=True)
    GlobalHydra.instance().clear()
    search = [f"file://{tmp_path / 'recipes'}", f"file://{tmp_path / 'conf'}",
              "pkg://compass_rl.conf"]
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose(config_name="dagger_bc", overrides=[
            *overrides, f"hydra.searchpath=[{','.join(search)}]"])
    GlobalHydra.instance().clear()
    return cfg


@pytest.fixture
def registries():
    """The page adds to the registries: restored after the test."""
    backbones, experts = dict(BACKBONES), dict(EXPERTS)
    yield
    for registry, saved in ((BACKBONES, backbones), (EXPERTS, experts)):
        registry.clear()
        registry.update(saved)
    register_configs()


def test_every_section_has_its_blocks():
    sections = _sections()
    for title in ("Add a backbone", "Add an engine", "Add an expert"):
        langs = [lang for lang, _ in sections[title]]
        assert "python" in langs and "yaml" in langs and "bash" in langs, title


def test_the_new_backbone_passes_the_shared_backbone_tests(registries, tmp_path):
    _run_python("Add a backbone", {})
    assert "meanfield" in BACKBONES
    checked = 0
    for name, test in inspect.getmembers(test_backbones, inspect.isfunction):
        params = list(inspect.signature(test).parameters)
        if name.startswith("test_") and params == ["name"]:
            test("meanfield")
            checked += 1
        elif name.startswith("test_") and params == ["name", "r_c"]:
            for r_c in (4.0, 0.0):
                test("meanfield", r_c)
            checked += 1
    assert checked >= 7
    (yaml,) = _write_yamls("Add a backbone", tmp_path)
    cfg = _compose_training(tmp_path, "backbone=meanfield", "backbone.hidden=64")
    settings = {k: v for k, v in OmegaConf.to_container(cfg.backbone, resolve=True).items()
                if k != "name"}
    assert backbone_config("meanfield", settings).hidden == 64
    with pytest.raises(Exception, match="heads"):  # the typed schema refuses a MAST key
        _compose_training(tmp_path, "backbone=meanfield", "backbone.heads=2")
    assert yaml.name == "meanfield.yaml"


def test_the_new_expert_flies_and_composes(registries, tmp_path):
    _run_python("Add an expert", {})
    _write_yamls("Add an expert", tmp_path)
    cfg = _compose_training(tmp_path, "expert=gentle")
    config = expert_config_from(OmegaConf.to_container(cfg.expert, resolve=True))
    assert config == EXPERTS["gentle"]


def test_every_command_of_the_page_composes_with_its_groups(registries, tmp_path):
    for section in ("Add a backbone", "Add an engine", "Add an expert"):
        if section != "Add an engine":  # the engine's block builds the LM: the slow test
            _run_python(section, {})
        _write_yamls(section, tmp_path)
    register_configs()
    commands = [shlex.split(line, comments=True)[1:] for lang, code in sum(_sections().values(), [])
                if lang == "bash" for line in code.splitlines() if line.startswith("python ")]
    assert len(commands) == 5
    for script, *args in commands:
        source = (ROOT / script).read_text()
        folder = re.search(r'config_path="([^"]+)"', source).group(1)
        name = re.search(r'config_name="([^"]+)"', source).group(1)
        overrides = [a for a in args if "=" in a]
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=str((ROOT / script).parent / folder),
                                   version_base="1.3"):
            # the training recipe's own groups (policy/, engine/) only where it reads them
            roots = ["recipes", "conf"] if folder == "config" else ["conf"]
            search = [f"file://{tmp_path / r}" for r in roots] + ["pkg://compass_rl.conf"]
            cfg = compose(config_name=name, overrides=[
                *overrides, f"hydra.searchpath=[{','.join(search)}]"])
        GlobalHydra.instance().clear()
        assert cfg is not None, " ".join([script, *args])


@pytest.mark.slow
def test_the_new_engine_builds_and_composes(tmp_path):
    _write_yamls("Add an engine", tmp_path)
    cfg = _compose_training(tmp_path, "engine=smollm2-ell20")
    assert cfg.engine.ell == 20 and cfg.traces.dir == "outputs/traces/smollm2-ell20"
    _run_python("Add an engine", {})
