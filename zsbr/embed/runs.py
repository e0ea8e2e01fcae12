"""The `embed_runs` table: the settings that shaped each cached (dataset, camera, detector, clip).

One row per `zsbr embed` run (schemas/embed_runs.json). A run with work records itself as
`started` in the same short write that registers its models, before the first cache row is
committed, and as `done` (or `failed`) with its counts at the end; a run with nothing to do is
recorded once, at the end. So every committed box has a recorded ranking, even after `kill -9`.

How candidates were ranked is part of a box's identity: the rank key (frame, detector_key, rank)
only means "the r-th best" under one ranking. OWLv2 ranks by objectness (text-free); OWL-ViT v1
by the best logit over a prompt list, recorded as its hash (`prompts:<sha256 prefix>`) and the
list itself.
"""

from __future__ import annotations

import hashlib
import json
import uuid
from dataclasses import dataclass, field, fields
from datetime import UTC, datetime

from zsbr import __version__
from zsbr.errors import ZsbrError
from zsbr.models.families import detector_of_key
from zsbr.storage import db

OBJECTNESS = "objectness"
STATUSES = ("started", "done", "failed")


@dataclass(frozen=True)
class Ranking:
    """What a detector's candidates are ranked by: `name` is recorded, `prompts` with it (v1)."""

    name: str | None  # objectness | prompts:<hash>; None = not recorded (legacy OWL-ViT v1 runs)
    prompts: tuple[str, ...] | None = None

    @classmethod
    def of(cls, detector_key: str, prompts) -> Ranking:
        """OWLv2 (model_key family owlv2) ranks by objectness; OWL-ViT v1 by `prompts`."""
        if detector_of_key(detector_key).ranks_by_objectness:
            return cls(OBJECTNESS)
        prompts = tuple(prompts)
        digest = hashlib.sha256(json.dumps(list(prompts)).encode()).hexdigest()[:12]
        return cls(f"prompts:{digest}", prompts)

    def fields(self) -> dict:
        """The embed_runs columns ranking, ranking_prompts."""
        return dict(ranking=self.name, ranking_prompts=None if self.prompts is None else list(self.prompts))

    def __str__(self) -> str:
        if self.name is None:
            return "an unrecorded ranking"
        if self.prompts is None:
            return self.name
        return f"{self.name} ({len(self.prompts)} prompts)"


@dataclass
class EmbedRun:
    """One row of embed_runs, filled in as the run goes."""

    dataset: str
    camera: str
    frames: str
    detector_key: str
    clip_key: str
    top_k: int
    k_crop: int
    all_patches: bool
    boxes_per_frame: int | None
    ranking: str | None
    ranking_prompts: list[str] | None
    status: str = "started"
    count_selected: int | None = None
    count_planned: int | None = None
    count_box_frames: int | None = None
    count_extended: int | None = None
    boxes_written: int | None = None
    crops_written: int | None = None
    frame_embeds_written: int | None = None
    started_at: datetime | None = field(default_factory=lambda: datetime.now(UTC))
    finished_at: datetime | None = None
    zsbr_version: str | None = __version__
    run_id: str = field(default_factory=lambda: uuid.uuid4().hex)

    @property
    def ranked_by(self) -> Ranking:
        return Ranking(self.ranking, None if self.ranking_prompts is None else tuple(self.ranking_prompts))

    def finish(self, status: str, counts: dict | None = None) -> EmbedRun:
        self.status = status
        self.finished_at = datetime.now(UTC)
        if counts is not None:
            self.boxes_written = counts.get("boxes", 0)
            self.crops_written = counts.get("crops", 0)
            self.frame_embeds_written = counts.get("frame_embeds", 0)
        return self

    def row(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def record(con, run: EmbedRun) -> None:
    """Insert the run's row, or bring an already recorded one (same run_id) up to date."""
    columns = [f.name for f in fields(EmbedRun) if f.name != "run_id"]
    update = ", ".join(f'"{c}" = excluded."{c}"' for c in columns)
    db.insert(con, "embed_runs", [run.row()], f"ON CONFLICT (run_id) DO UPDATE SET {update}")


def recorded_rankings(con, dataset: str, camera: str, detector_key: str) -> dict[str | None, Ranking]:
    """The rankings of every run that computed boxes for (dataset, camera, detector_key), or may
    have (started and never finished): name -> Ranking; the key None stands for runs whose
    ranking was not recorded."""
    found = con.execute(
        """
        SELECT ranking, any_value(ranking_prompts) FROM embed_runs
        WHERE dataset = ? AND camera = ? AND detector_key = ?
          AND (coalesce(count_box_frames, 0) > 0 OR coalesce(boxes_written, 0) > 0 OR status <> 'done')
        GROUP BY ranking
        """,
        [dataset, camera, detector_key],
    ).fetchall()
    return {name: Ranking(name, None if prompts is None else tuple(prompts)) for name, prompts in found}


def check_extension(
    recorded: dict,
    ranking: Ranking,
    dataset: str,
    camera: str,
    detector_key: str,
    count_extended: int,
    cached_per_frame: int,
) -> bool:
    """May `count_extended` frames with cached boxes get more, ranked by `ranking`?

    Refuses (ZsbrError) when another ranking is recorded for these boxes: the new ranks would
    mean "next best" under another order than the cached ones. Returns True when some ranking is
    not recorded (legacy runs): the mapper must then check, frame by frame, that the cached boxes
    are the best ones under `ranking` before it adds the next.
    """
    if not count_extended or ranking.name == OBJECTNESS:  # objectness: the only way OWLv2 ever ranked
        return False
    others = [r for name, r in recorded.items() if name is not None and name != ranking.name]
    if others:
        raise ZsbrError(
            f"embed {dataset}/{camera}: {count_extended} cached frames would get more boxes, but their boxes were "
            f"ranked by {' and '.join(map(str, others))} and this run ranks by {ranking}: the new ranks would mix two "
            f"rankings. Keep what is cached (--top-k {cached_per_frame}, no --all-patches), rank with the recorded "
            "prompts again (the catalog's detection prompts and [embed] generic_detection_prompts, jobs/tasks.toml), "
            f"or drop these boxes and recompute them: {drop_command(dataset, camera, detector_key)}"
        )
    return None in recorded or not recorded


def drop_command(dataset: str, camera: str, detector_key: str) -> str:
    """The command that forgets a (dataset, camera, detector)'s boxes, their crops and run records."""
    values = {
        k: v.replace("'", "''") for k, v in dict(dataset=dataset, camera=camera, detector_key=detector_key).items()
    }
    where = " AND ".join(f"{k} = '{v}'" for k, v in values.items())
    delete = "; ".join(f"DELETE FROM {table} WHERE {where}" for table in ("crops", "boxes", "embed_runs"))
    return f'zsbr sql --write --allow-cache-loss "{delete}"'


def settings_summary(con):
    """Per (dataset, camera, detector, clip): what the recorded runs asked for (a relation)."""
    return con.sql(
        """
        SELECT dataset, camera, detector_key, clip_key,
               string_agg(DISTINCT frames, ', ' ORDER BY frames) AS frames,
               max(boxes_per_frame) AS boxes,
               max(top_k) AS top_k,
               bool_or(all_patches) AS all_patches,
               max(k_crop) AS k_crop,
               string_agg(DISTINCT CASE WHEN ranking IS NULL THEN 'unrecorded'
                                        WHEN ranking_prompts IS NULL THEN ranking
                                        ELSE ranking || ' (' || len(ranking_prompts) || ' prompts)' END, ', ') AS ranking,
               count(*) AS runs,
               count(*) FILTER (status <> 'done') AS unfinished,
               max(coalesce(finished_at, started_at)) AS last_run
        FROM embed_runs
        GROUP BY ALL
        ORDER BY ALL
        """
    )
