"""User-facing error types shared by every subcommand.

The CLI turns these into one line on stderr and an exit status (DESIGN.md §8): 2 for a usage mistake,
3 for bad input (a corrupt message, a missing file, a malformed dataset or config).
"""


class RsdfmError(Exception):
    """Base class of every error the CLI reports as one line without a traceback."""

    exit_code = 3


class UsageError(RsdfmError):
    """The command line or a config names something that cannot work (exit 2)."""

    exit_code = 2


class InputError(RsdfmError):
    """An input file is missing, truncated or malformed (exit 3)."""

    exit_code = 3
