"""The one exception type for expected, user-facing errors."""


class UserError(Exception):
    """Bad input or an unusable file: the CLI prints the message on one line and exits with code 2."""
