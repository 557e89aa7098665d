"""The paper's experiments: CSV, PNG figures and a markdown report, side by side with the paper.

    python recipes/evaluate.py experiment=scalability               # the released weights
    python recipes/evaluate.py experiment=all checkpoint=<path> baselines.nocomm=<path> scale=paper

Every policy flies from the same seeded initial conditions. Each experiment writes into
``<out_dir>/<experiment>/``; ``report.md`` in ``out_dir`` holds every section run, each
with the paper's published numbers beside ours. The last line of output is one JSON
object: the sections written and the report's path. An experiment that produced no data
(every centralised-LLM flight failed) is written into the report, then the run exits with
an error naming it. Everything else goes to stderr. The experiments write into a staging
folder whose entries replace those of ``out_dir`` once the report is written: a failed or
killed evaluation leaves an earlier one as it was.
"""

if __name__ == "__main__":  # --help and misspelt keys are answered before torch is imported
    from compass_rl.cli import preflight

    preflight(__file__, "config/evaluate", "evaluate")

import time
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from compass_rl.checkpoint import RUN_KEYS, load_checkpoint
from compass_rl.cli import emit_result, run_folder
from compass_rl.inputs import seed
from compass_rl.release import resolve_checkpoint
from compass_rl.expert import expert_config_from
from compass_rl.errors import one_line_errors
from compass_rl.log import get_logger
from compass_rl.evaluation.evaluate import EvalContext, no_data_message
from compass_rl.evaluation.experiments import EXPERIMENTS
from compass_rl.config import dataclass_from_mapping
from compass_rl.io import staged_folder, write_text_atomic
from compass_rl.evaluation.llm_controller import LLMControllerConfig
from compass_rl.precision import keep_freed_memory


log = get_logger("compass_rl.evaluate")


@hydra.main(version_base="1.3", config_path="config/evaluate", config_name="evaluate")
@one_line_errors
def main(cfg: DictConfig) -> None:
    keep_freed_memory()
    # config (interpolations such as backbone.r_c = ${env.r_c} resolved once, here)
    OmegaConf.resolve(cfg)
    seed(cfg.seed)
    names = list(EXPERIMENTS) if cfg.experiment == "all" else [str(cfg.experiment)]
    unknown = [n for n in names if n not in EXPERIMENTS]
    if unknown:
        raise SystemExit(f"experiment={cfg.experiment!r} is unknown: choose one of "
                         f"{sorted(EXPERIMENTS)} or all")
    # a release's name or folder becomes its verified weights file
    cfg.checkpoint = cfg.checkpoint and str(resolve_checkpoint(cfg.checkpoint))
    for key, path in cfg.baselines.items():
        cfg.baselines[key] = path and str(resolve_checkpoint(path))
    checkpoints = {"checkpoint": cfg.checkpoint, **{f"baselines.{k}": v
                                                    for k, v in cfg.baselines.items()}}
    engines = {}
    for key, path in checkpoints.items():
        if path:  # fail before flying: a missing file, or a checkpoint of another engine
            state = load_checkpoint(path, expect=RUN_KEYS)
            engines[key] = (state["fingerprint"].get("engine") or {}).get("name")  # oracle: None
    wrong = {k: e for k, e in engines.items() if cfg.engine and e and e != cfg.engine}
    if wrong:
        raise SystemExit(f"engine={cfg.engine} but {wrong} were trained with another engine: "
                         "pass their engine= or checkpoints of that engine")
    if len({e for e in engines.values() if e}) > 1:
        raise SystemExit(f"the checkpoints were trained with different engines {engines}: "
                         "compare runs of one engine (train the baselines with the same engine=)")
    llm = None
    if cfg.llm.enabled:
        settings = {k: v for k, v in OmegaConf.to_container(cfg.llm).items()
                    if k not in ("enabled", "max_agents")}
        llm = dataclass_from_mapping(LLMControllerConfig, settings)
    out_dir = run_folder(cfg.out_dir)  # -m: each job in out_dir/<job number>
    ctx = EvalContext(out_dir=out_dir, checkpoint=cfg.checkpoint,
                      baselines=dict(OmegaConf.to_container(cfg.baselines)), llm_config=llm,
                      llm_max_agents=int(cfg.llm.max_agents),
                      env=dict(OmegaConf.to_container(cfg.env)),
                      expert_config=expert_config_from(
                          OmegaConf.to_container(cfg.expert)),
                      settings={}, seed=int(cfg.seed), hardware=str(cfg.hardware),
                      progress=bool(cfg.progress))
    with staged_folder(out_dir, replaces=("report.md", *names)) as stage:
        ctx.out_dir = stage
        sections, timings = run_experiments(ctx, cfg, names)
        write_report(cfg, stage, sections, timings,
                     engine=next(iter(engines.values()), None))
    report = out_dir / "report.md"
    log.info(f"wrote {report}")
    missing = no_data_message(sections)
    if missing:
        raise SystemExit(f"{missing}: see {report}")
    emit_result({"sections": [s.name for s in sections], "report": str(report),
                 "wall_s": timings})


def run_experiments(ctx: EvalContext, cfg: DictConfig, names: list[str]) -> tuple[list, dict]:
    """Every experiment of ``names`` in ``ctx``: its report section and its wall time."""
    sections, timings = [], {}
    for name in names:
        t0 = time.time()
        log.info(f"experiment {name} ...")
        ctx.settings = OmegaConf.to_container(cfg.scale[name])
        sections.append(EXPERIMENTS[name](ctx))
        timings[name] = time.time() - t0
    return sections, timings


def write_report(cfg: DictConfig, folder: Path, sections: list, timings: dict, *,
                 engine: str | None) -> None:
    """``report.md`` (every section, the paper's numbers beside ours) and one
    ``<name>/<name>.md`` per section, into ``folder``."""
    header = (f"# COMPASS evaluation report\n\nCheckpoint `{cfg.checkpoint}` (engine "
              f"`{engine}`); scale `{HydraConfig.get().runtime.choices['scale']}`; seed "
              f"{cfg.seed}; hardware: {cfg.hardware}. Each section gives its N and trials; the "
              "paper's numbers are quoted beside ours, and where ours are worse, they are "
              "worse.\n")
    body = "\n".join(f"## {s.title}\n\n{s.body}\n\n_Wall time: {timings[s.name]:.0f} s._\n"
                     for s in sections)
    write_text_atomic(folder / "report.md", header + "\n" + body)
    for s in sections:
        write_text_atomic(folder / s.name / f"{s.name}.md", f"## {s.title}\n\n{s.body}")


if __name__ == "__main__":
    main()
