"""Which models a retrieval loads: the ones the dataset's cache was embedded with, unless named.

The `embed_runs` table records each (detector, clip) pair a dataset was embedded with, and
`models` their names and dtypes. With no --detector / --clip, retrieve takes the dataset's one
cached pair (or, among several, the one the task names); a flag overrides its model and narrows
the pairs the other is taken from. The models' text encoders run in the dtype the cache was made
in (`--dtype cache`) or the one asked for. Names are resolved once, outside any connection.
"""

from __future__ import annotations

from typing import NamedTuple

from zsbr.errors import ZsbrError
from zsbr.models import ModelRef, choose_dtype, load_clip, load_detector, resolve_model
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

CACHE_DTYPE = "cache"  # --dtype cache: the dtype the dataset's cache was made in (cache_dtype)

_CACHED_RUNS = """
SELECT DISTINCT d.name_or_path, c.name_or_path, r.detector_key, r.clip_key
FROM embed_runs AS r
JOIN models AS d ON d.model_key = r.detector_key
JOIN models AS c ON c.model_key = r.clip_key
WHERE r.dataset = $dataset AND ($camera IS NULL OR r.camera = $camera)
ORDER BY ALL
"""


class CachedPair(NamedTuple):
    detector: str  # name_or_path as recorded in `models`
    clip: str
    detector_key: str
    clip_key: str


def is_cached(con, dataset: str, detector_key: str, clip_key: str) -> bool:
    """Whether the dataset's cache holds boxes of the detector and frame embeddings of the CLIP."""
    return con.execute(
        "SELECT EXISTS (SELECT 1 FROM boxes WHERE dataset = $dataset AND detector_key = $d) "
        "AND EXISTS (SELECT 1 FROM frame_embeds WHERE dataset = $dataset AND clip_key = $c)",
        {"dataset": dataset, "d": detector_key, "c": clip_key},
    ).fetchall()[0][0]


def cached_pairs(con, dataset: str, camera: str | None = None) -> list[CachedPair]:
    """The (detector, clip) pairs the dataset (that camera, if given) has cache rows of, any dtype."""
    rows = con.execute(_CACHED_RUNS, {"dataset": dataset, "camera": camera}).fetchall()
    return [CachedPair(*row) for row in rows if is_cached(con, dataset, row[2], row[3])]


def cache_dtype(con, dataset: str, detector_keys: dict, clip_keys: dict, device: str = "cpu") -> str:
    """The dtype the dataset's cache holds for two models, given their {dtype: model_key}
    (ModelRef.keys): the one dtype with both boxes and CLIP rows cached; where several are, the
    one `--dtype auto` picks on `device` (fp32 on a CPU, whatever its instructions), else an error
    naming them; where none is, auto's choice (retrieve then says what the cache lacks)."""
    cached = [dtype for dtype in detector_keys if is_cached(con, dataset, detector_keys[dtype], clip_keys[dtype])]
    if len(cached) == 1:
        return cached[0]
    auto = choose_dtype("auto", device).dtype
    if not cached or auto in cached:
        return auto
    raise ZsbrError(
        f"dataset {dataset!r} is cached with these models in {' and '.join(cached)}: choose one with --dtype"
    )


def choose_pair(
    pairs: list[CachedPair], task, dataset: str, detector: ModelRef | None, clip: ModelRef | None
) -> tuple[str, str]:
    """(detector, clip) names for the models not given: the one cached pair that fits what was
    given, or among several the task's own; where none fits, the task's (retrieve then says what
    the cache lacks)."""
    fitting = sorted(
        {
            (p.detector, p.clip)
            for p in pairs
            if (detector is None or p.detector_key in detector.keys().values())
            and (clip is None or p.clip_key in clip.keys().values())
        }
    )
    if len(fitting) > 1:
        fitting = [pair for pair in fitting if pair == (task.detector, task.clip)] or fitting
    if len(fitting) > 1:
        listed = "; ".join(f"--detector {d} --clip {c}" for d, c in fitting)
        raise ZsbrError(f"dataset {dataset!r} is cached with several model pairs: choose one ({listed})")
    if not pairs and detector is None and clip is None:
        raise ZsbrError(
            f"dataset {dataset!r} has no cached embeddings here: run `zsbr embed --dataset {dataset}` first"
        )
    return fitting[0] if fitting else (task.detector, task.clip)


def retrieval_models(warehouse: Warehouse, task, config):
    """(detector, clip) loaded for `task`'s retrieval under `config` (a RetrieveConfig).
    Hashing weights and loading models take seconds: done outside any connection."""
    detector = _resolved(config.detector, "detector")
    clip = _resolved(config.clip, "clip")
    if detector is None or clip is None:
        with db.read(warehouse) as con:
            pairs = cached_pairs(con, config.dataset, config.camera or task.camera)
        detector_name, clip_name = choose_pair(pairs, task, config.dataset, detector, clip)
        detector = detector or _resolved(detector_name, "detector")
        clip = clip or _resolved(clip_name, "clip")
    if config.dtype == CACHE_DTYPE:
        with db.read(warehouse) as con:
            dtype = cache_dtype(con, config.dataset, detector.keys(), clip.keys(), config.device)
    else:
        dtype = choose_dtype(config.dtype, config.device).dtype
    return load_detector(detector, dtype, config.device), load_clip(clip, dtype, config.device)


def _resolved(name_or_path: str | None, kind: str) -> ModelRef | None:
    try:
        return resolve_model(name_or_path, kind) if name_or_path else None
    except ZsbrError as exc:
        raise ZsbrError(f"{exc} (retrieve takes the directories as --detector DIR --clip DIR)") from exc
