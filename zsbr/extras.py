"""Which optional extra of zsbr installs a module, and the one line that says so when it is missing.

`pip install zsbr` (the core) ingests robomimic HDF5 and answers `zsbr sql`; every other path
imports its libraries when it runs, from one of the extras in pyproject.toml. A command run
without its extra fails with a ModuleNotFoundError somewhere below it; `needed` turns that into a
ZsbrError naming the `pip install 'zsbr[EXTRA]'` to run, which the entry point prints as one line.
"""

from __future__ import annotations

import contextlib

from zsbr.errors import ZsbrError

# The top-level module -> the extra of pyproject.toml that installs it (or its package's deps).
EXTRAS = {
    "tensorflow": "rlds",
    "tensorflow_datasets": "rlds",
    "importlib_resources": "rlds",
    "av": "lerobot",
    "robosuite": "sim",
    "mujoco": "sim",
    "numba": "sim",
    "scipy": "sim",
    "cv2": "sim",
    "termcolor": "sim",
    "torch": "models",
    "transformers": "models",
    "huggingface_hub": "models",
    "safetensors": "models",
    "tokenizers": "models",
    "ray": "ray",
    "faiss": "search",
}
# robosuite itself is not in an extra: its pin mink==0.0.5 would force numpy<2 (see the README).
AFTER = {"sim": " && pip install --no-deps robosuite==1.5.2"}


def explain(exc: ModuleNotFoundError, what: str) -> str | None:
    """The one line for `what` (e.g. "zsbr embed") missing an extra's module, or None if `exc` is
    about a module no extra installs (a bug, left to surface as one)."""
    module = (exc.name or "").partition(".")[0]
    extra = EXTRAS.get(module)
    if extra is None:
        return None
    return f"{what} needs {module}, which is not installed: pip install 'zsbr[{extra}]'{AFTER.get(extra, '')}"


@contextlib.contextmanager
def needed(what: str):
    """Run the block, turning a missing extra's module into a ZsbrError that names the extra."""
    try:
        yield
    except ModuleNotFoundError as exc:
        line = explain(exc, what)
        if line is None:
            raise
        raise ZsbrError(line) from exc
