"""What the Ray engines share (embed's actor pool, ingest's read tasks): importing Ray lazily,
a session that joins a running Ray or starts one (and stops only what it started), and the
ZsbrError a worker raised, from under Ray's wrappers. Only the Ray engines import this module.
"""

from __future__ import annotations

from contextlib import contextmanager

from zsbr.errors import ZsbrError


def import_ray():
    try:
        import ray
        import ray.data
    except ImportError as exc:
        raise ZsbrError(
            "--engine ray needs Ray Data: pip install 'zsbr[ray]' (or 'ray[data]'); `make install` installs it"
        ) from exc
    return ray


@contextmanager
def ray_session(address: str | None):
    """Ray, initialised: the instance this process already joined, else `address` (None: a
    local one, or the cluster `ray start` runs here), shut down again on leaving."""
    ray = import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, logging_level="WARNING")
    try:
        yield ray
    except Exception as exc:  # a ZsbrError raised in a worker is the one to report
        cause = zsbr_cause(exc)
        if cause is None:
            raise
        raise cause from exc
    finally:
        if started_here:
            ray.shutdown()


def zsbr_cause(exc: BaseException) -> ZsbrError | None:
    """The ZsbrError a worker raised, found through RayTaskError.cause and __cause__ chains."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        cause = getattr(exc, "cause", None)  # RayTaskError: the worker's own exception
        if isinstance(cause, ZsbrError):
            return cause
        if isinstance(exc, ZsbrError) and type(exc) is ZsbrError:
            return exc
        exc = cause if isinstance(cause, BaseException) else (exc.__cause__ or exc.__context__)
    return None
