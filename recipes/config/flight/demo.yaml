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
# folder of the flights and report.md; a folder holding a report is refused unless overwrite
out_dir: outputs/demo
overwrite: false
progress: true
# name: {klass, command, switch_to, switch_at, n_agents, duration}; klass as in the corpus
# (vague: a concept, a zero-shot class never trained on)
flights:
  plain: {klass: plain, command: proceed due southwest}
  abbreviation: {klass: abbreviation, command: advance NE.}
  opposite: {klass: opposite, command: advance away from South}
  map: {klass: map, command: make your way toward the top-left corner of the screen}
  clock: {klass: clock, command: "cruise to 1:30 o'clock"}
  numeric: {klass: numeric, command: head 158.5 degrees}
  hold: {klass: hold, command: hold still}
  concept: {klass: vague, command: all units toward the sunset}
  stop_switch: {klass: plain, command: proceed northwestwards, switch_to: all units stop,
                switch_at: 10}
  n1024: {klass: clock, command: "steer at twelve o'clock", n_agents: 1024, duration: 10,
          settle_window: 5}

hydra:
  searchpath:
    - pkg://compass_rl.conf
  run:
    dir: ${out_dir}
  output_subdir: null
  job:
    chdir: false
