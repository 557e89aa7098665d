"""Training: the recipe's parts (``parts.make_*``), DAgger collection, the TBPTT loss, the
curriculum and its aids (reader pretraining, the fold), and a run's folder and settings."""
