# Sizes for this machine's 2 CPU cores (SmolLM2): the paper's experiments, smaller.
scalability:
  # team sizes (paper: 8 ... 1024)
  sizes: [8, 16, 32, 64, 128, 256]
  # flight length [s] (paper: 30)
  duration: 30.0
  # metrics over the last settle seconds (paper: 15)
  settle: 15.0
  # fleets per N
  trials: 2
centralized_llm:
  # team sizes the LLM is asked to control
  sizes: [4, 8]
  # prompt variants: baseline | no_uniform | image
  prompts: [baseline, no_uniform]
  # flight length [s]
  duration: 5.0
diversity:
  # commanded heading of the vague phrasings [deg]
  heading: 90
  # class of the four hard phrasings (test split, first template): vague (the paper's
  # concepts, never trained on) or a training class such as clock
  hard_class: vague
  # team sizes
  sizes: [16, 64]
  # trials per N (paper: 10)
  trials: 3
  # flight length [s]
  duration: 20.0
  # settled window [s]
  settle: 10.0
generalization:
  # classes whose test prompts are flown (null: those the checkpoint trained on)
  classes: null
  # flights per cardinal direction and category (paper: 4)
  per_direction: 4
  # robots
  n_agents: 64
  # flight length [s]
  duration: 30.0
  # settled window [s]
  settle: 10.0
stop_switch:
  # time of the switch to "stop" [s] (paper: 15)
  switch_at: 15.0
  # robots (paper: 64)
  n_agents: 64
  # trials (paper: 10)
  trials: 4
  # flight length [s]
  duration: 30.0
  # residual drift over the last settle seconds
  settle: 5.0
rose16:
  # robots (paper: 64)
  n_agents: 64
  # flight length [s] (paper: 60)
  duration: 30.0
  # settled window [s]
  settle: 10.0
  # flights per direction family, spread evenly over its headings (paper: 20, 20, 24, 16)
  trials: {cardinals: 8, intercardinals: 8, secondary intercardinals: 16, numeric bearings: 8}
ceiling:
  # few-shot examples before each command (from training prompts of the training classes)
  shots: 5
  # Numeric test bearings asked (seeded); concepts and secondary intercardinals: one
  # test prompt per phrasing
  numeric: 64
engines:
  # engines compared, the reference first (hub engines are skipped when not cached locally)
  engines: [smollm2, gemma3-270m, tiny, qwen3-0.6b, qwen3-1.7b, qwen3-4b]
  # engine whose layers are swept
  sweep_engine: smollm2
  # training prompts of the probe's linear head (plain class, split evenly over the four
  # cardinal headings)
  train_prompts: 128
  # test-split prompts per probe test set (in-training templates, held-out templates,
  # concepts), split evenly over the four cardinal headings
  test_prompts: 64
  # COMPASS-MLP flights per cardinal direction (N = 1, test-split plain prompts)
  per_direction: 4
  # flight length [s]
  duration: 20.0
  # settling window the error is measured over [s]
  settle: 10.0
  # checkpoint per engine ({engine: path}) flown in place of training one
  checkpoints: {}
  # recipes/dagger_bc.py overrides of the MLP oracle every engine's run starts from
  oracle: [stage=oracle, backbone=mlp, "data.classes=[plain]", "env.team_sizes=[8]", env.fleets=4,
    train.epochs=12, train.updates_per_epoch=25, data.test_prompts_per_class=8]
  # recipes/dagger_bc.py overrides of every engine's run from the oracle ({oracle}: its
  # checkpoint), the demo's reader stage on the plain class (g from the token " toward", as
  # the Makefile's GOAL_INIT): every engine gets the same recipe and budget
  train: [stage=language, backbone=mlp, model.context=command, train.backbone_lr=0,
    'model.goal.init=" toward"', model.goal.deep=false, loss.reader_kl_weight=0,
    "init_from={oracle}", "data.classes=[plain]",
    data.prompts_per_class=192,
    "env.team_sizes=[8]", env.fleets=4, train.epochs=3, train.updates_per_epoch=25,
    pretrain.steps=1000, data.test_prompts_per_class=8]
delays:
  # robots (on the dense neighbour path: below backbone.sparse_from)
  n_agents: 128
  # message delays k [control steps]
  delays: [0, 1, 2, 5, 10]
  # message loss probabilities p
  losses: [0.0, 0.1, 0.3, 0.5, 0.8]
  # fleets per setting
  trials: 2
  # flight length [s]
  duration: 20.0
  # settled window [s]
  settle: 10.0
feedback:
  # robots
  n_agents: 64
  # flight length per prompt [s] (every reasoning step after the first is probed)
  duration: 8.0
  # test prompts per moving training class, spread over the rose
  per_class: 2
  # size of the random change of π, relative to |π|
  eps: 0.01
  # the LM's dtype in these flights (auto | float32 | bfloat16 | float16; null: the checkpoint's)
  engine_dtype: null
confidence:
  # robots
  n_agents: 64
  # flight length [s]
  duration: 30.0
  # settled window [s]
  settle: 10.0
  # fleets flown at once (the rollout of each batch is kept in memory)
  fleets: 34
  # the run's test flights flown (null: all of them; 0: none)
  test_flights: null
  # concept prompts per cardinal heading
  per_direction: 4
  # secondary intercardinals (16-point wrapper), spread over their sectors
  secondary: 16
