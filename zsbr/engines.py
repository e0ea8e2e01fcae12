"""The engines a job can run on, one list for every job that has them (ingest, embed): `local`
runs in this process, `ray` on a Ray cluster (zsbr.ray_support)."""

from __future__ import annotations

from zsbr.errors import ZsbrError

ENGINES = ("local", "ray")


def check_engine(job: str, engine: str, ray_options: dict[str, bool]) -> None:
    """`engine` is one of ENGINES, and a local one sets none of `ray_options` (name -> whether the
    job's config sets it), which only Ray reads."""
    if engine not in ENGINES:
        raise ZsbrError(f"{job} engine {engine!r}: expected one of {ENGINES}")
    given = [name for name, is_set in ray_options.items() if is_set]
    if engine == "local" and given:
        raise ZsbrError(f"{job} {', '.join(given)}: options of --engine ray only")
