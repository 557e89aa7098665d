"""TensorDict modules of compass_rl (installed as ``compass_rl.modules``).

The reasoning and spatial modules (LMReasoner, FeedbackAdapter, MASTPolicy) arrive with
the language and backbone layers.
"""
