# Programs P || cue: the multiple-choice prompt and a fixed cue, no thinking trace (the
# embedded LMs' sampled traces make z read worse: docs/results.md#thinking-traces).

# trace store of this engine (missing traces are generated)
dir: outputs/traces/${engine.name}
# traces per prompt; robot i reads trace i mod k (paper: 64)
k: 1
# sampling seed (part of the trace key)
seed: 0
# multiple-choice wrapper: 8 or 16
rose: 8
# fixed text the program ends with after the trace, before f and g ("": none); a list of
# texts gives neighbouring robots of one prompt different cues in turn
cue: The fleet should fly
# bound on the stored keys and values of the programs, each with its kept rest token [GB]:
# programs are then encoded when first read and the least recently read give their slots
# up; null: every program is encoded up front (refused when that exceeds the device's memory)
cache_gb: null
# folder where the programs' encoded keys and values (without a cache_gb bound) are kept
# and read back by the next run of the same engine, precision and programs (the
# curriculum's stages share out_dir/prefix); null: each run encodes them
prefix_dir: null
sampling:
  # softmax temperature (paper: 0.6)
  temperature: 0.6
  # nucleus mass (paper: 0.95)
  top_p: 0.95
  # top-k cut (paper: 20)
  top_k: 20
  # thinking length in tokens (paper: 160; 0: no thinking)
  max_new_tokens: 0
