"""zsbr.log: a command line shows the library's warnings on stderr as their message alone, once."""

from __future__ import annotations

import logging
import subprocess
import sys

from zsbr.log import LOGGER, StderrHandler, show_warnings


def test_a_warning_reaches_the_stderr_of_the_moment_once_however_often_it_is_configured(capsys):
    show_warnings()
    show_warnings()
    assert sum(isinstance(h, StderrHandler) for h in logging.getLogger(LOGGER).handlers) == 1
    logging.getLogger("zsbr.storage.db").warning("zsbr: migrated warehouse w to format 4")
    logging.getLogger("zsbr.storage.db").info("not shown")
    assert capsys.readouterr().err == "zsbr: migrated warehouse w to format 4\n"  # capsys swapped sys.stderr


def test_every_entry_point_shows_them_and_a_root_handler_does_not_print_them_twice():
    program = (
        "import logging, sys\n"
        "logging.basicConfig(format='root: %(message)s')\n"
        "from zsbr.entry import entry_point\n"
        "main = entry_point('p')(lambda: logging.getLogger('zsbr.x').warning('careful'))\n"
        "sys.exit(main())\n"
    )
    done = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stdout, done.stderr) == (0, "", "careful\n")
