# Fly the released COMPASS weights on a handful of commands: python recipes/demo.py
# Each flight writes <out_dir>/<name>/metrics.json and headline.png; the report table
# (report.md) is printed at the end. Test-split commands of the corpus (never trained on).

defaults:
  # the env's physics and neighbour search (compass_rl/conf/env/flight.yaml)
  - env: flight
  - override hydra/job_logging: tqdm
  - _self_

# the policy flown: a release's name (compass: the released weights) or folder, or a
# training checkpoint
checkpoint: compass
# robots per flight, unless a flight names its own
n_agents: 64
# flight length [s], unless a flight names its own
duration: 20
# metrics over the last settle_window seconds of each flight
settle_window: 8
# seed of the initial conditions (flight i starts from seed + i)
seed: 0
# the flight drawn as flight.gif (its name below); null: no GIF
gif: stop_switch
# folder of the flights and report.md
out_dir: outputs/demo
# replace a demo already in out_dir; false: refuse to fly into it
overwrite: false
# progress bars
progress: true
# name: {klass, command, switch_to, switch_at, n_agents, duration, settle_window}; klass as in
# the corpus (vague: a concept, a zero-shot class never trained on)
flights:
  # one test prompt per training class: Plain
  plain: {klass: plain, command: proceed due southwest}
  # Abbreviation
  abbreviation: {klass: abbreviation, command: advance NE.}
  # Opposite
  opposite: {klass: opposite, command: advance away from South}
  # Map
  map: {klass: map, command: make your way toward the top-left corner of the screen}
  # Clock
  clock: {klass: clock, command: "cruise to 1:30 o'clock"}
  # Numeric
  numeric: {klass: numeric, command: head 158.5 degrees}
  # Hold
  hold: {klass: hold, command: hold still}
  # a concept: zero-shot
  concept: {klass: vague, command: all units toward the sunset}
  # "stop" at 15 s, its residual speed over the last 5 s (the paper's stop switch)
  stop_switch: {klass: plain, command: proceed northwestwards, switch_to: all units stop, switch_at: 15, duration: 25, settle_window: 5}
  # the paper's headline flight, 1024 robots
  n1024: {klass: clock, command: "steer at twelve o'clock", n_agents: 1024, duration: 10, settle_window: 5}

hydra:
  # shared config groups (env/) shipped with the package
  searchpath:
    - pkg://compass_rl.conf
  run:
    # hydra's run folder is the current one: the recipe creates out_dir once its result is
    # written (a refused or failed run creates none)
    dir: .
  # no .hydra/ from hydra itself
  output_subdir: null
  job:
    # run in the folder it was started from (paths stay relative to it)
    chdir: false
