# The COMPASS policy around its backbone, as released: z read at g (with g's vector per LM
# layer), decoded by the backbone, f = rest + psi(pi) fed back.
defaults:
  # the typed schema (compass_rl/conf/schemas.py): an unknown key or a wrong type is refused
  - /compass_schema/model@_here_: model
  - _self_

# how z enters the backbone: latent (the paper: z into its input MLP) | command (the reader
# variant: z -> the reader's estimate of the commanded velocity -> a backbone of the
# oracle's shape)
context: latent
goal:
  # learned tokens after f in every reasoning step; z is read at the last, g (1: the
  # paper's single goal token; m > 1 adds m - 1 learned positions to each LM pass)
  tokens: 1
  # text whose last token's embedding g starts at ("": a random direction at the scale of
  # the LM's tokens, drawn from seed)
  init: " toward"
  # g also learns one vector per LM layer after the first, added to its residual stream
  # before that layer in units of that state's root-mean-square (deep prompt tuning; the LM
  # stays frozen and the programs' cached keys and values stay valid); false: the paper's g,
  # at the input only
  deep: true
feedback:
  # width of psi's hidden layer
  hidden: 256
  # text whose last token's embedding f rests at: f = rest + psi(pi), and f = rest in the
  # language stage ("": 0, the paper's psi; f = 0 is a singular point of the LM's RMSNorm)
  rest: "."
reader:
  # width of the command reader's hidden layer (the z -> commanded-velocity head)
  hidden: 256
  # reader output: 0 (regress the command) | K (softmax mix of K headings 360/K apart and
  # stop; 16 resolves Clock's 30 deg steps)
  anchors: 16
