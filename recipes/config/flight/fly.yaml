# Fly one policy under a language command, score it and draw the headline figure.
# (Its own folder: here `policy=` is a plain key, not the training recipe's backbone group.)
# Every key can be overridden on the command line: python recipes/fly.py n_agents=1024 command="go east"

defaults:
  # the expert policy=expert flies: paper (the paper's centralised oracle) | neighbour (the
  # neighbour-only expert, the one training imitates by default)
  - expert: paper
  # the env's physics and neighbour search (compass_rl/conf/env/flight.yaml), shared with
  # the other flight recipes; override keys as env.r_c=6
  - env: flight
  - override hydra/job_logging: tqdm
  - _self_

# controller that flies: compass (the COMPASS policy of checkpoint) | expert (the centralised
# oracle) | centralized_llm (one LLM for the whole fleet, settings under llm:)
policy: compass
# the COMPASS policy policy=compass flies: a release's name (compass: the released weights,
# compass_rl/weights/; paper_g: the paper's g alone) or folder, or a training checkpoint
# (recipes/dagger_bc.py writes <out_dir>/<stage>/checkpoints/last.pt)
checkpoint: compass
# precision of the checkpoint's LM (its engine.dtype): auto | float32 | bfloat16; null: as
# the checkpoint trained
engine_dtype: null
# autocast dtype of the checkpoint's backbone, reader and psi: auto | float32 | bfloat16;
# null: as the checkpoint trained
compute_dtype: null
# operator command (at most 200 characters); its ground-truth heading is looked up from the
# words, and a command with two directions, a negation or a move and a stop is refused
command: go east
# a text file holding the command, - for stdin; it replaces command and takes any text
# (commas too, which hydra's command line reads as a sweep); null: use command
command_file: null
# ground-truth heading [deg, North 0, East 90, clockwise] for free text, recorded in
# [0, 360) (400 flies and records 40); null: look it up
heading: null
# target speed [m/s]; null: 5 for directions, 0 for stop
speed: null
# hold the fleet in place, and say "command not understood", when its robots read the command
# with a mean confidence below this (policy=compass with an anchor reader; docs/language.md):
# a number in [0, 1], 0: never hold; null: the default threshold
min_confidence: null
# optional second command, e.g. stop; null: none
switch_to: null
# time [s] at which switch_to takes over
switch_at: null
# robots per fleet
n_agents: 64
# flight length [s]
duration: 30
# metrics are computed over the last settle_window seconds
settle_window: 15
# fleets flown in parallel, each from its own seed (seed, fleet)
fleets: 1
# base seed of the initial conditions
seed: 0
# folder for metrics.json and headline.png
out_dir: outputs/fly/${now:%Y-%m-%d_%H-%M-%S}
# replace a flight already in out_dir; false: refuse to fly into it
overwrite: false
# also write flight.gif: the fleet, its graph, speeds and the COM path over time (fleet 0)
animate: false
# show a progress bar
progress: true


llm:
  # OpenAI-compatible endpoint (a local `transformers serve`, or a hosted provider)
  base_url: http://127.0.0.1:8000/v1
  # model id the server knows (transformers serve: the folder it serves); required
  model: ""
  # name of the environment variable holding the API key (required for a hosted endpoint)
  api_key_env: null
  # baseline (uniform spacing) | no_uniform (no spacing request) | image (picture attached)
  prompt: baseline
  # control steps per LLM query; actions are held in between (10: 1 Hz at dt = 0.1 s)
  control_every: 10
  # further attempts after a malformed reply (the error is sent back to the model)
  max_retries: 2
  # seconds to wait for one reply before the flight stops
  timeout_s: 120
  # sampling temperature
  temperature: 0.0
  # reply budget in tokens; null: reply_tokens_per_robot x N + 64
  max_tokens: null
  # tokens one [ax, ay] pair takes (reply budget and context check)
  reply_tokens_per_robot: 16
  # the model's context window in tokens (SmolLM2: 8192); checked before the flight
  context_tokens: 8192
  # local tokenizer folder to count prompt tokens; null: estimate 1 token per 2 characters
  tokenizer: null
  # decimals of the states written into the prompt
  decimals: 1

hydra:
  # shared config groups (expert/) shipped with the package
  searchpath:
    - pkg://compass_rl.conf
  run:
    # hydra's run folder is the current one: the recipe creates out_dir once its result is
    # written (a refused or failed run creates none)
    dir: .
  sweep:
    # -m: the jobs' parent folder
    dir: ${out_dir}
    # -m: each job's folder under it, out_dir/<job number>
    subdir: ${hydra.job.num}
  # no .hydra/ from hydra itself
  output_subdir: null
  job:
    # run in the folder it was started from (paths stay relative to it)
    chdir: false
