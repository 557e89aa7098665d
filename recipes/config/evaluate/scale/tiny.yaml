# Smoke-test sizes (engine=tiny checkpoints): every experiment end to end in seconds.
defaults:
  # every setting not given here: the cpu sizes
  - cpu
  - _self_

scalability:
  # team sizes
  sizes: [4, 8]
  # flight length [s]
  duration: 2.0
  # metrics over the last settle seconds
  settle: 1.0
  # fleets per N
  trials: 1
centralized_llm:
  # team sizes the LLM is asked to control
  sizes: [2]
  # prompt variants
  prompts: [baseline]
  # flight length [s]
  duration: 1.0
diversity:
  # team sizes
  sizes: [4, 8]
  # trials per N
  trials: 1
  # flight length [s]
  duration: 2.0
  # settled window [s]
  settle: 1.0
generalization:
  # flights per cardinal direction and category
  per_direction: 1
  # robots
  n_agents: 8
  # flight length [s]
  duration: 2.0
  # settled window [s]
  settle: 1.0
stop_switch:
  # time of the switch to "stop" [s]
  switch_at: 1.0
  # robots
  n_agents: 8
  # trials
  trials: 2
  # flight length [s]
  duration: 2.0
  # residual drift over the last settle seconds
  settle: 0.5
rose16:
  # robots
  n_agents: 8
  # flight length [s]
  duration: 2.0
  # settled window [s]
  settle: 1.0
  # flights per direction family, spread evenly over its headings
  trials: {cardinals: 2, intercardinals: 2, secondary intercardinals: 4, numeric bearings: 2}
ceiling:
  # few-shot examples before each command (from training prompts of the training classes)
  shots: 2
  # Numeric test bearings asked (seeded); concepts and secondary intercardinals: one
  # test prompt per phrasing
  numeric: 3
engines:
  # engines compared, the reference first (hub engines are skipped when not cached locally)
  engines: [tiny]
  # engine whose layers are swept
  sweep_engine: tiny
  # training prompts of the probe's linear head (plain class, split evenly over the four
  # cardinal headings)
  train_prompts: 16
  # test-split prompts per probe test set (in-training templates, held-out templates,
  # concepts), split evenly over the four cardinal headings
  test_prompts: 8
  # COMPASS-MLP flights per cardinal direction (N = 1, test-split plain prompts)
  per_direction: 1
  # flight length [s]
  duration: 2.0
  # settling window the error is measured over [s]
  settle: 1.0
  # recipes/dagger_bc.py overrides of the MLP oracle every engine's run starts from
  # ({folder}: this experiment's runs/)
  oracle: [stage=oracle, backbone=mlp, train.epochs=1, train.updates_per_epoch=3, eval.every=1,
    eval.duration=2, eval.final_duration=2, eval.n_agents=8, env.fleets=2, "env.team_sizes=[8]",
    env.episode_seconds=3, backbone.hidden=32, backbone.layers=2, "data.classes=[plain]",
    data.prompts_per_class=2, data.val_prompts_per_class=1, data.test_prompts_per_class=1,
    logger.backend=csv]
  # recipes/dagger_bc.py overrides of every engine's run from the oracle ({oracle}: its
  # checkpoint; {folder}: this experiment's runs/)
  train: [stage=language, backbone=mlp, model.context=command, train.backbone_lr=0,
    'model.goal.init=" toward"', model.goal.deep=false, loss.reader_kl_weight=0,
    "init_from={oracle}", "data.classes=[plain]",
    train.epochs=1, train.updates_per_epoch=3,
    eval.every=1, eval.duration=2, eval.final_duration=2, eval.n_agents=8, env.fleets=2,
    "env.team_sizes=[8]", env.episode_seconds=3, backbone.hidden=32, backbone.layers=2,
    data.prompts_per_class=2, data.val_prompts_per_class=1, data.test_prompts_per_class=1,
    traces.k=1, buffer.batch_slices=2, pretrain.steps=5, logger.backend=csv,
    "traces.dir={folder}/traces"]
delays:
  # robots (on the dense neighbour path: below backbone.sparse_from)
  n_agents: 8
  # message delays k [control steps]
  delays: [0, 2]
  # message loss probabilities p
  losses: [0.0, 0.5]
  # fleets per setting
  trials: 1
  # flight length [s]
  duration: 2.0
  # settled window [s]
  settle: 1.0
feedback:
  # robots
  n_agents: 8
  # flight length per prompt [s] (every reasoning step after the first is probed)
  duration: 3.0
  # test prompts per moving training class, spread over the rose
  per_class: 1
  # size of the random change of π, relative to |π|
  eps: 0.01
  # the LM's dtype in these flights (auto | float32 | bfloat16 | float16; null: the checkpoint's)
  engine_dtype: null
confidence:
  # robots
  n_agents: 8
  # flight length [s]
  duration: 2.0
  # settled window [s]
  settle: 1.0
  # fleets flown at once (the rollout of each batch is kept in memory)
  fleets: 34
  # the run's test flights flown (null: all of them; 0: none)
  test_flights: 4
  # concept prompts per cardinal heading
  per_direction: 1
  # secondary intercardinals (16-point wrapper), spread over their sectors
  secondary: 4
