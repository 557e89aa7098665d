"""Sample thinking traces for corpus prompts and store them (resumable).

    python recipes/generate_traces.py engine=smollm2 k=8 prompts.per_class=4
    python -m compass_rl.language.traces list outputs/traces/smollm2

The last line of output is one JSON object with the counts (prompts, reused, sampled,
corrupt) and the store's folder, the only line on stdout.
"""

if __name__ == "__main__":  # --help and misspelt keys are answered before torch is imported
    from compass_rl.cli import preflight

    preflight(__file__, "config", "generate_traces")


import hydra
from omegaconf import DictConfig, OmegaConf

from compass_rl.cli import emit_result
from compass_rl.language.engines import EngineConfig, make_engine
from compass_rl.errors import one_line_errors
from compass_rl.config import dataclass_from_mapping
from compass_rl.precision import keep_freed_memory
from compass_rl.language.traces import SamplingConfig, TraceStore, generate_traces, select_prompts


@hydra.main(version_base="1.3", config_path="config", config_name="generate_traces")
@one_line_errors
def main(cfg: DictConfig) -> None:
    keep_freed_memory()
    # config (interpolations such as backbone.r_c = ${env.r_c} resolved once, here)
    OmegaConf.resolve(cfg)
    engine_config = dataclass_from_mapping(EngineConfig, OmegaConf.to_container(cfg.engine))
    sampling = dataclass_from_mapping(SamplingConfig, OmegaConf.to_container(cfg.sampling))
    sel = OmegaConf.to_container(cfg.prompts)
    prompts = select_prompts(split=sel["split"], classes=sel["classes"],
                             per_class=sel["per_class"], text=sel["text"],
                             seed=sel["corpus_seed"])
    # engine and store
    engine = make_engine(engine_config)
    store = TraceStore(cfg.traces_dir, engine=engine.identity)
    # sampling
    stats = generate_traces(engine, store, prompts, k=int(cfg.k), sampling=sampling,
                            seed=int(cfg.seed), rose=int(cfg.rose),
                            batch_size=int(cfg.batch_size), mix_prompts=bool(cfg.mix_prompts),
                            progress=bool(cfg.progress))
    emit_result({**stats, "traces_dir": str(store.root), "engine": engine_config.name})


if __name__ == "__main__":
    main()
