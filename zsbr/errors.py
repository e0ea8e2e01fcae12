"""The one exception type a user sees: a one-line message naming the input and what is wrong."""


class ZsbrError(Exception):
    """An error caused by the user's input or environment; the CLI prints it and exits non-zero."""
