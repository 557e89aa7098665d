# Language-only communication ablation (paper): neighbours' states written into each robot's
# prompt at every reasoning step, z read at the learned register g, a per-robot MLP readout.
# Trains in stage=language with model.context=latent:
#   python recipes/dagger_bc.py backbone=language_only model.context=latent
defaults:
  # the typed schema (compass_rl/conf/schemas.py): an unknown key or a wrong type is refused
  - /compass_schema/backbone@_here_: language_only
  - _self_

# backbone name
name: language_only
# readout width (MAST's size: 256)
hidden: 256
# readout residual blocks (MAST's depth: 4)
layers: 4
# the readout hears nobody: 0 by definition (neighbours arrive only as text)
r_c: 0.0
# unused by the readout (no messages)
max_neighbors: 32
# unused by the readout
neighbor_mode: auto
# unused by the readout
sparse_from: 512
# hidden widths of the input MLP h0 = MLP([z || x]); []: one layer of width hidden
encoder_hidden: []
# initialisation seed
seed: 0
# neighbours within this distance [m] are written into the prompt (the env's r_c: 4)
text_radius: 4.0
# at most this many of them, nearest first (each adds ~25 tokens to every robot's prompt)
text_neighbors: 6
# decimals of the numbers in the text
decimals: 1
