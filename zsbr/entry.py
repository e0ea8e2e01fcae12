"""What every command-line entry point does with errors: `zsbr`, the jobs/ scripts, the benchmarks.

A ZsbrError (an error the user can fix) is one line on stderr and exit code 2; Ctrl-C is a line
and 130. So is a fault of the machine, wherever it surfaced (zsbr.storage.faults: a full disk,
memory running out, a damaged database file): one line naming the file or limit and what to do,
exit code 2. Anything else is a bug in zsbr: its traceback, then a line saying so, and exit code 1.
The library's warnings (zsbr.log) are shown on stderr while it runs.
"""

from __future__ import annotations

import functools
import os
import sys
import traceback

from zsbr.errors import ZsbrError
from zsbr.log import show_warnings


def entry_point(prog: str):
    """Decorate a `main(...) -> int | None` so it returns its exit code as above."""

    def decorate(main):
        @functools.wraps(main)
        def run(*args, **kwargs) -> int:
            show_warnings()
            try:
                return int(main(*args, **kwargs) or 0)
            except ZsbrError as exc:
                print(f"{prog}: error: {_fault(exc) or exc}", file=sys.stderr)
                return 2
            except KeyboardInterrupt:
                print(f"{prog}: interrupted; the warehouse is unchanged by the unfinished step", file=sys.stderr)
                return 130
            except BrokenPipeError:
                # whoever read the output stopped (`zsbr sql ... | head`): nothing is wrong, nothing more to say
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit's flush
                return 141  # 128 + SIGPIPE, what a shell reports for a writer its reader left
            except Exception as exc:
                fault = _fault(exc)
                if fault:
                    print(f"{prog}: error: {fault}", file=sys.stderr)
                    return 2
                traceback.print_exc()
                print(
                    f"{prog}: internal error: a bug in zsbr, not a problem with your input or files; "
                    "please report it with the traceback above",
                    file=sys.stderr,
                )
                return 1

        return run

    return decorate


def _fault(exc: BaseException) -> str | None:
    """The one line for a full disk, exhausted memory or a damaged database in `exc`'s chain."""
    try:
        from zsbr.storage import faults

        return faults.explain(exc)
    except Exception:  # reading the error must never hide it: the usual report follows
        return None
