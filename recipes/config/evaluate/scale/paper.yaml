# The paper's sizes, trials and durations (a GPU machine).
defaults:
  # every setting not given here: the cpu sizes
  - cpu
  - _self_

scalability:
  # team sizes
  sizes: [8, 16, 32, 64, 128, 256, 512, 1024]
  # fleets per N
  trials: 1
centralized_llm:
  # team sizes the LLM is asked to control
  sizes: [8, 16, 32, 64]
  # prompt variants: baseline | no_uniform | image
  prompts: [baseline, no_uniform, image]
  # flight length [s]
  duration: 30.0
diversity:
  # team sizes
  sizes: [8, 16, 32, 64, 128]
  # trials per N
  trials: 10
  # flight length [s]
  duration: 30.0
  # settled window [s]
  settle: 15.0
generalization:
  # settled window [s]
  settle: 15.0
stop_switch:
  # trials
  trials: 10
rose16:
  # flight length [s]
  duration: 60.0
  # settled window [s]
  settle: 15.0
  # flights per direction family, spread evenly over its headings
  trials: {cardinals: 20, intercardinals: 20, secondary intercardinals: 24, numeric bearings: 16}
ceiling:
  # few-shot examples before each command (from training prompts of the training classes)
  shots: 5
  # Numeric test bearings asked (seeded); concepts and secondary intercardinals: one
  # test prompt per phrasing
  numeric: 128
engines:
  # engines compared, the reference first (hub engines are skipped when not cached locally)
  engines: [qwen3-0.6b, qwen3-1.7b, qwen3-4b, smollm2, gemma3-270m, tiny]
  # engine whose layers are swept
  sweep_engine: qwen3-1.7b
  # training prompts of the probe's linear head (plain class, split evenly over the four
  # cardinal headings)
  train_prompts: 256
  # test-split prompts per probe test set (in-training templates, held-out templates,
  # concepts), split evenly over the four cardinal headings
  test_prompts: 128
delays:
  # robots (on the dense neighbour path: below backbone.sparse_from)
  n_agents: 256
  # fleets per setting
  trials: 4
  # flight length [s]
  duration: 30.0
  # settled window [s]
  settle: 15.0
feedback:
  # robots
  n_agents: 64
  # flight length per prompt [s] (every reasoning step after the first is probed)
  duration: 30.0
  # test prompts per moving training class, spread over the rose
  per_class: 8
  # size of the random change of π, relative to |π|
  eps: 0.01
  # the LM's dtype in these flights (auto | float32 | bfloat16 | float16; null: the checkpoint's)
  engine_dtype: null
