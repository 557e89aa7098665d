"""The project's error types and the one-line reporting every recipe uses.

A recipe wrapped in :func:`one_line_errors` reports a refused input or an unreadable file as
one line on stderr (``error: ...``) and exits with status 2. ``HYDRA_FULL_ERROR=1`` shows
the traceback instead.
"""

import functools
import os
import sys

#: The exit status of a refused command.
EXIT_REFUSED = 2


class CompassError(Exception):
    """Base of the errors a user can fix by changing an input."""


class ConfigError(CompassError, ValueError):
    """A setting, a command or an argument that cannot be used as given."""


class CheckpointError(CompassError, ValueError):
    """A checkpoint or a run folder that cannot be read, or does not match the run."""


#: Raised by the project's own checks and reported in one line. Library errors that are
#: not listed here keep their traceback: they are bugs, not inputs.
REPORTED = (CompassError, ValueError, FileNotFoundError, FileExistsError)


def one_line(err: BaseException) -> str:
    """The message of ``err`` on one line."""
    return " ".join(str(err).split()) or type(err).__name__


def one_line_errors(main):
    """Decorate a recipe's task function: refusals become one line and exit status 2."""

    @functools.wraps(main)
    def wrapped(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except SystemExit as stop:
            if isinstance(stop.code, str):  # a recipe's own refusal
                if os.environ.get("HYDRA_FULL_ERROR") == "1":
                    raise
                print(f"error: {one_line(stop.code)}", file=sys.stderr)
                raise SystemExit(EXIT_REFUSED) from None
            raise
        except REPORTED as err:
            if os.environ.get("HYDRA_FULL_ERROR") == "1":
                raise
            print(f"error: {one_line(err)}", file=sys.stderr)
            raise SystemExit(EXIT_REFUSED) from None

    return wrapped
