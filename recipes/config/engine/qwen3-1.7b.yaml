# Qwen/Qwen3-1.7B from the Hugging Face hub or its local cache (28 layers).
defaults:
  # the typed schema (compass_rl/conf/schemas.py): an unknown key or a wrong type is refused
  - /compass_schema/engine@_here_: engine
  - _self_

# engine name (part of every trace key)
name: qwen3-1.7b
# tiny | gguf | pretrained
kind: pretrained
# hub id or local folder; offline, point it at a folder holding the downloaded model
source: Qwen/Qwen3-1.7B
# never contact the hub (set true on offline machines with the model cached)
local_files_only: false
# extraction depth ell in [1, L]: z is read after the first ell layers; null: the last layer
ell: 27
# dtype of the weights, prefix cache and latent step: auto (bfloat16 on CUDA and on CPUs
# with AMX or AVX512-BF16, else float32) | float32 | bfloat16 | float16
dtype: auto
# torch device of the LM
device: cpu
# longest program accepted [tokens]; null: the model's max_position_embeddings
max_context: null
