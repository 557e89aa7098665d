# The paper's COMPASS policy: g from a random direction at the LM's input alone.
defaults:
  - compass
  - _self_

goal:
  # a random direction at the scale of the LM's tokens, drawn from seed
  init: ""
  # g at the input only
  deep: false
