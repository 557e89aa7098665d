# The paper's programs P || T: 64 sampled 160-token thinking traces per prompt, no cue.
defaults:
  - cue
  - _self_

# one trace per robot
k: 64
# the program ends with the trace
cue: ""
# programs are encoded on demand: every program at once would be terabytes (7,255 prompts
# x 64 traces of ~220 tokens, ~24 MB each on qwen3-1.7b in bf16); one round flies 16 fleets
# of 32 and of 64 robots, each robot on its own trace: 1,536 programs, ~37 GB
cache_gb: 40
# folder where the programs' encoded keys and values (without a cache_gb bound) are kept
# and read back by the next run of the same engine, precision and programs (the
# curriculum's stages share out_dir/prefix); null: each run encodes them
prefix_dir: null
sampling:
  # the paper's thinking length
  max_new_tokens: 160
