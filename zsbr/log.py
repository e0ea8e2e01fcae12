"""Warnings of the library go through `logging`: a module says `logging.getLogger(__name__).warning(...)`.

`show_warnings()` is what a command line does with them (`zsbr.entry.entry_point` calls it, and
so every `zsbr` command, jobs/ script and benchmark): each record of the `zsbr` loggers at WARNING or
above is written to stderr as its message alone, one line, as the prints it replaces wrote it. A
program that imports zsbr as a library configures `logging` its own way instead.
"""

from __future__ import annotations

import logging
import sys

LOGGER = "zsbr"  # the parent of every module's logger


class StderrHandler(logging.StreamHandler):
    """A handler writing to `sys.stderr` as it is when a record comes (a caller or pytest may swap it)."""

    def __init__(self):
        super().__init__()
        self.setFormatter(logging.Formatter("%(message)s"))

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:  # StreamHandler's __init__ sets it; the property decides
        pass


def show_warnings() -> None:
    """zsbr's warnings on stderr, once per process however often it is called; they do not also
    reach the root logger's handlers (a library that configured those would print them twice)."""
    logger = logging.getLogger(LOGGER)
    if not any(isinstance(handler, StderrHandler) for handler in logger.handlers):
        logger.addHandler(StderrHandler())
    logger.setLevel(logging.WARNING)
    logger.propagate = False
