# Sample K thinking traces per selected corpus prompt with a reasoning engine and store them.
#   python recipes/generate_traces.py engine=smollm2 k=8 prompts.per_class=4
defaults:
  # reasoning engine: tiny | smollm2 | gemma3-270m | qwen3-0.6b | qwen3-1.7b | qwen3-4b | hf (engine.source=...)
  - engine: smollm2
  - override hydra/job_logging: tqdm
  - _self_

# traces per prompt (paper: 64, one per robot; a CPU-sized default)
k: 4
# seed of the sampling (part of every trace key)
seed: 0
# multiple-choice wrapper: 8 (8-point rose + Stop) or 16 (16-point rose, zero-shot)
rose: 8
# traces sampled per generate call, all of one prompt unless mix_prompts (so a regenerated
# entry reproduces the original)
batch_size: 16
# fill each call with traces of several prompts of one length (faster where k is small; a
# regenerated entry then reproduces the original only up to float rounding)
mix_prompts: false
# the store's folder; one folder per engine and wrapper version
traces_dir: outputs/traces/${engine.name}
# show a progress bar
progress: true

prompts:
  # corpus split to draw from: train | val | test
  split: train
  # corpus classes; null: the seven training classes (plain ... hold)
  classes: null
  # prompts drawn per class (seeded); null: every prompt of the class and split
  per_class: 2
  # explicit commands instead of a corpus selection, e.g. ["go east", "stop"]; null: use the corpus
  text: null
  # seed of the per-class draw and of the corpus split
  corpus_seed: 0

sampling:
  # softmax temperature (paper: 0.6)
  temperature: 0.6
  # nucleus mass (paper: 0.95)
  top_p: 0.95
  # top-k cut (paper: 20)
  top_k: 20
  # trace length in new tokens (paper: 160); 0: no trace
  max_new_tokens: 160

hydra:
  # shared config groups (hydra/job_logging/tqdm) shipped with the package
  searchpath:
    - pkg://compass_rl.conf
  run:
    # hydra's own files go next to the traces, not ./outputs/<date>
    dir: ${traces_dir}/.hydra_runs/${now:%Y-%m-%d_%H-%M-%S}
  job:
    # run in the folder it was started from (paths stay relative to it)
    chdir: false
