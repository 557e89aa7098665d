"""compass_rl: language-commanded flocking with reasoning-space feedback (COMPASS)."""

__version__ = "0.1.0"
