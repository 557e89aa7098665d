"""The language side: operator commands and their headings, the corpus and its seeded draws,
the programs (traces) the LM reads, and the frozen LM itself (engines, kernels, the cached
prefix attention)."""
