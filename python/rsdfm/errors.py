"""User-facing error types shared by every subcommand.

Library code raises these and knows no exit status; the CLI (``rsdfm.cli``) alone turns them into one
line on stderr and an exit status (docs/design.md §17): 2 for a usage mistake, 3 for bad input.
"""


class RsdfmError(Exception):
    """Base class of every error the CLI reports as one line without a traceback."""


class UsageError(RsdfmError):
    """The command line or a config names something that cannot work."""


class InputError(RsdfmError):
    """An input file is missing, truncated or malformed (a corrupt message, a missing file, a malformed
    dataset or config)."""
