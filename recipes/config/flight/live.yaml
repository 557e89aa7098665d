# Steer one fleet from a browser, in real time: python recipes/live.py n_agents=256
# (or policy=expert). It serves a page on host:port and prints its address to stderr.
# Every key can be overridden on the command line: python recipes/live.py policy=expert port=0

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
# oracle)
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
# the command flown from the start (read as fly.py reads it); the page sends the next ones
command: go east
# ground-truth heading [deg, North 0, East 90, clockwise] of a free-text command; null: look it up
heading: null
# hold a command's robots in place, and say "command not understood", when they read it with
# a mean confidence below this (policy=compass with an anchor reader; docs/language.md): a
# number in [0, 1], 0: never hold; null: the default threshold
min_confidence: null
# robots in the fleet
n_agents: 256
# seed of the initial conditions (each reset draws the next ones) and of message losses
seed: 0
# address the page is served on; a non-loopback host also needs allow_remote=true
host: 127.0.0.1
# port of the page; 0 picks a free one (the address printed says which)
port: 8765
# serve on a non-loopback host (anyone who can reach it can steer the fleet)
allow_remote: false
# origins besides the page's own address that may open it, e.g. [http://myhost.lan:8765]
allowed_origins: []
# the websocket's token, in the printed address (?token=...); null: a random one per run
token: null
# target rate multiplier at the start (simulated s per wall s, 1/16 .. 16; the page changes it)
rate: 1.0
# wall seconds to serve, then stop and print the run's rates as one JSON line; null: until Ctrl-C
duration: null
# progress bars while a checkpoint's programs are encoded
progress: true


hydra:
  # shared config groups (expert/) shipped with the package
  searchpath:
    - pkg://compass_rl.conf
  run:
    # live flight writes no file: hydra's run folder is the current one
    dir: .
  # no .hydra/ from hydra itself
  output_subdir: null
  job:
    # run in the folder it was started from (paths stay relative to it)
    chdir: false
