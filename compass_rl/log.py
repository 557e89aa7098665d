"""Progress messages of the recipes and the library: ``logging`` loggers written to stderr
through tqdm, so a message never breaks an open progress bar.

The recipes' hydra config selects ``hydra/job_logging: tqdm``
(``compass_rl/conf/hydra/job_logging/tqdm.yaml``): every ``compass_rl`` logger at INFO,
one message per line on stderr; stdout keeps the recipes' JSON results alone. A script
that composes the modules in Python calls :func:`log_to_stderr` for the same output.
"""

from __future__ import annotations

import logging
import sys

from tqdm.auto import tqdm


class TqdmHandler(logging.StreamHandler):
    """Writes each record with ``tqdm.write``: open bars are redrawn below the message."""

    def __init__(self, stream=None):
        super().__init__(stream if stream is not None else sys.stderr)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=self.stream)
            self.flush()
        except Exception:  # noqa: BLE001 - logging's own contract: report, never raise
            self.handleError(record)


def get_logger(name: str) -> logging.Logger:
    """The logger of module ``name`` (``__name__``)."""
    return logging.getLogger(name)


def log_to_stderr(level: int = logging.INFO) -> None:
    """Show compass_rl's messages on stderr outside the recipes (idempotent)."""
    root = logging.getLogger("compass_rl")
    if not any(isinstance(h, TqdmHandler) for h in root.handlers):
        handler = TqdmHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        root.addHandler(handler)
    root.setLevel(level)
