# Smoke-test sizes (engine=tiny checkpoints): every experiment end to end in seconds.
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
  # commanded heading of the vague phrasings [deg]
  heading: 90
  # team sizes
  sizes: [4, 8]
  # trials per N
  trials: 1
  # flight length [s]
  duration: 2.0
  # settled window [s]
  settle: 1.0
generalization:
  # classes whose test prompts are flown (null: those the checkpoint trained on)
  classes: null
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
  # flights per direction family
  trials: {cardinals: 2, intercardinals: 2, secondary intercardinals: 4, numeric bearings: 2}
engines:
  # engines compared, the reference first (hub engines are skipped when not cached locally)
  engines: [tiny]
  # engine whose layers are swept
  sweep_engine: tiny
  # training prompts of the head (plain class, cardinal directions)
  train_prompts: 16
  # held-out vague prompts it is scored on
  test_prompts: 8
delays:
  # robots (the issue: 256; dense neighbour path, so below policy.sparse_from)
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
