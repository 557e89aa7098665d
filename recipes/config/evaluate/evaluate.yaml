# The paper's experiments: python recipes/evaluate.py experiment=<name> checkpoint=<path>
#   experiment=all runs every one and writes report.md; scale=paper gives the paper's sizes.
defaults:
  # the expert flown beside COMPASS: paper (the paper's centralised oracle) | neighbour (the
  # neighbour-only expert, the one training imitates by default)
  - expert: paper
  # the env's physics and neighbour search (compass_rl/conf/env/flight.yaml), shared with
  # fly.py and live.py; override keys as env.r_c=6
  - env: flight
  # sizes, trials and durations per experiment: cpu (this machine) | paper | tiny (smoke tests)
  - scale: cpu
  - override hydra/job_logging: tqdm
  - _self_

# scalability | centralized_llm | diversity | generalization | stop_switch | rose16 | ceiling |
#   engines | delays | feedback | confidence | all
experiment: all
# the COMPASS policy: a release's name (compass: the released weights, compass_rl/weights/;
# paper_g: the paper's g alone) or folder, or a training checkpoint (recipes/dagger_bc.py
# writes <out_dir>/<stage>/checkpoints/last.pt)
checkpoint: compass
# engine the checkpoints must have been trained with (e.g. smollm2); null: any, but one
engine: null
# trained ablations flown beside COMPASS (null: skipped, and the report says so)
baselines:
  # backbone=nocomm checkpoint
  nocomm: null
  # backbone=language_only checkpoint
  language_only: null
# fly the centralised LLM controller (the llm settings of recipes/config/flight/fly.yaml)
llm:
  # false: not flown; true: flown with the settings below
  enabled: false
  # largest N the LLM is flown at (its prompt grows with N; larger N is skipped, reported)
  max_agents: 64
  # OpenAI-compatible endpoint
  base_url: http://127.0.0.1:8000/v1
  # model id the server knows
  model: ""
  # environment variable holding the API key (hosted endpoints)
  api_key_env: null
  # control steps per LLM query (actions held in between)
  control_every: 10
  # further attempts after a malformed reply
  max_retries: 2
  # seconds to wait for one reply
  timeout_s: 120
  # the model's context window in tokens
  context_tokens: 8192
  # reply budget in tokens; null: 16 per robot + 64
  max_tokens: null
# base seed of every initial condition (every policy flies the same ones)
seed: 0
# run folder: <experiment>/ with CSV and PNG files, and report.md
out_dir: outputs/eval/${experiment}
# progress bars
progress: true
# the machine, as the report states it
hardware: "2 CPU cores (no GPU)"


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
