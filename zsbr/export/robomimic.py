"""--to robomimic: the source HDF5 with a retrieval as two robomimic filter keys.

`mask/zsbr_<task>` lists the retrieved demos and `mask/zsbr_<task>_failure` the other scored ones,
as byte strings of demo names (robomimic's layout), so robomimic's `train.hdf5_filter_key =
"zsbr_<task>"` trains on the retrieval. Masks of the same names are replaced, others kept. A copy
of the source gets them (OUT), or the source itself (--in-place); either way a temporary copy is
changed and renamed over the target, so a crash leaves the target as it was.

Only a file whose demos are exactly the dataset's episodes of that source is written: the same
demo names (episodes.source_episode, i.e. the episode id less any --episode-prefix) and lengths
(num_steps = len(actions) = num_samples). A dataset of several source files is exported one file
at a time (`--source FILE` picks it): robomimic trains on one file, and a filter key names demos
of its own file only.

With --unit segment|prefix, a new file instead (never in place): the source cut to the task's
segments rows of that unit, one demo per segment (`write_cut`). robomimic 0.3.0 orders demos by
the number after `demo_` (`int(name[5:])`), so the cut demos are demo_0, demo_1, ... in the
source's demo order then segment order, and each says where it came from in its attributes:
zsbr_source_demo, zsbr_unit, zsbr_segment_index, zsbr_source_start_step and zsbr_source_end_step
(inclusive), zsbr_score, beside num_samples (end - start + 1) and the source demo's own
attributes. Every array of a demo (actions, states, rewards, dones, obs/*, next_obs/*) is the
source's rows [start_step, end_step]; data.attrs are the source's with `total` recounted. Masks:
`mask/zsbr_<task>_segments` (or `_prefixes`) lists every cut demo, and each mask of the source
(train, valid, ...) lists the cut demos of its demos.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from zsbr.errors import ZsbrError
from zsbr.export.config import ExportConfig
from zsbr.export.reader import RetrievalExport
from zsbr.ingest.robomimic import RobomimicSource
from zsbr.retrieve.decisions import TINY_WARNING
from zsbr.storage.atomic import atomic_output, exclusive


@dataclass(frozen=True)
class Source:
    """One ingested source file of the dataset."""

    uri: str
    format: str
    lengths: dict[str, int]  # demo name (source_episode) -> num_steps


def export_robomimic(export: RetrievalExport, config: ExportConfig) -> tuple[Path, list[str]]:
    """Write the masks; returns the file written and lines for the summary."""
    if export.segments is not None:
        return export_cut(export, config)
    sources = dataset_sources(export)
    path, uri = locate(sources, config)
    target = path if config.in_place else Path(config.out).resolve()
    if not config.in_place and target == path:
        raise ZsbrError(f"{config.out} is the source file itself: pass --in-place to add the masks to it")
    uri, demos, masks = prepare(export, config, sources, path, uri)  # refusals come before any write
    with exclusive(path) if config.in_place else contextlib.nullcontext():
        if config.in_place:  # again under the lock: another export may have changed the file meanwhile
            uri, demos, masks = prepare(export, config, sources, path, uri)
        with atomic_output(target) as tmp:
            shutil.copyfile(path, tmp)
            shutil.copymode(path, tmp)
            write_masks(tmp, masks, mask_attrs(export, uri))
    retrieved, failure = masks.values()
    lines = [f"  mask/{key}: {len(names)} demos" for key, names in masks.items()]
    unscored = len(demos) - len(retrieved) - len(failure)
    if unscored:
        lines.append(f"  {unscored} demo(s) of the file have no decision (in neither mask)")
    if config.in_place:
        lines.append(f"  {path} changed: a later `zsbr ingest` of it re-ingests it (new filter keys)")
    return target, lines


def prepare(
    export: RetrievalExport, config: ExportConfig, sources: dict[str, Source], path: Path, uri: str | None
) -> tuple[str, dict[str, int], dict[str, list[str]]]:
    """Check the file against the dataset; the source it is, its demos and the masks to write."""
    demos = file_demos(path)
    uri = uri or match_source(path, demos, sources, config.dataset)
    check_demos(path, demos, sources[uri], config.dataset)
    return uri, demos, mask_members(export, uri, list(demos), config.mask_key)


def dataset_sources(export: RetrievalExport) -> dict[str, Source]:
    episodes = export.episodes.to_pylist()
    sources: dict[str, Source] = {}
    for row in episodes:
        source = sources.setdefault(row["source_uri"], Source(row["source_uri"], row["source_format"], {}))
        source.lengths[row["source_episode"]] = row["num_steps"]
    return sources


def locate(sources: dict[str, Source], config: ExportConfig) -> tuple[Path, str | None]:
    """The file to read and the source it stands for (None: decided by its demos, see match_source)."""
    dataset = config.dataset
    formats = sorted({s.format for s in sources.values()})
    if "robomimic" not in formats:
        raise not_robomimic(dataset, formats)
    if config.source:
        path = Path(config.source).resolve()
        if not path.is_file():
            raise ZsbrError(f"--source {config.source}: no such file")
        if str(path) in sources:
            uri = str(path)
        else:
            uri = next(iter(sources)) if len(sources) == 1 else None  # the one source, moved
    elif len(sources) > 1:
        raise ZsbrError(
            f"dataset {dataset!r} mixes {len(sources)} source files ({describe(sources)}): --to robomimic "
            "writes one file; pick its source with --source FILE (one export per file)"
        )
    else:
        (uri,) = sources
        path = Path(uri)
        if not path.is_file():
            raise ZsbrError(
                f"{uri}, the source of dataset {dataset!r}, is not there any more: pass --source FILE where it is now"
            )
    if uri is not None and sources[uri].format != "robomimic":
        raise not_robomimic(dataset, [sources[uri].format])
    return path, uri


@dataclass(frozen=True)
class Cut:
    """One demo of the cut file: the source demo's rows start..end (inclusive)."""

    name: str
    source_demo: str
    segment_index: int
    start: int
    end: int
    score: float

    @property
    def length(self) -> int:
        return self.end - self.start + 1


def export_cut(export: RetrievalExport, config: ExportConfig) -> tuple[Path, list[str]]:
    """--unit segment|prefix: a new file of the source's demos cut to the segments."""
    sources = dataset_sources(export)
    path, uri = locate(sources, config)
    target = Path(config.out).resolve()
    if target == path:
        raise ZsbrError(f"{config.out} is the source file itself: --unit {config.unit} writes a new file, name another")
    demos = file_demos(path)  # refusals come before any write
    uri = uri or match_source(path, demos, sources, config.dataset)
    check_demos(path, demos, sources[uri], config.dataset)
    cuts = segment_cuts(export, uri, list(demos))
    with atomic_output(target) as tmp:
        write_cut(path, tmp, cuts, export.unit, config.mask_key, mask_attrs(export, uri))
    count_demos = len({c.source_demo for c in cuts})
    return target, [
        f"  {len(cuts)} demo(s) cut from {count_demos} of the file's {len(demos)} demos, "
        f"{sum(c.length for c in cuts)} samples; mask/{config.mask_key} lists them"
    ]


def segment_cuts(export: RetrievalExport, uri: str, order: list[str]) -> list[Cut]:
    """The cut demos of the source's segments rows: demo_0, demo_1, ... in file then segment order."""
    rows = [r for r in export.segments.to_pylist() if r["source_uri"] == uri]
    if not rows:
        raise ZsbrError(
            f"no {export.unit} rows of task {export.task.name!r} on the episodes of {uri} (dataset "
            f"{export.decisions.dataset!r}): nothing to cut"
        )
    position = {demo: i for i, demo in enumerate(order)}
    rows.sort(key=lambda r: (position[r["source_episode"]], r["segment_index"]))
    return [
        Cut(f"demo_{i}", r["source_episode"], r["segment_index"], r["start_step"], r["end_step"], r["score"])
        for i, r in enumerate(rows)
    ]


def write_cut(source: Path, path: Path, cuts: list[Cut], unit: str, key: str, attrs: dict) -> None:
    """Write the cut file at `path`: the source's other top-level objects and attributes, its demos
    cut, the masks mapped onto the cut demos and mask/<key> listing them all."""
    try:
        with h5py.File(source, "r") as src, h5py.File(path, "w") as dst:
            _copy_attrs(src, dst)
            for name in src:
                if name not in ("data", "mask"):
                    src.copy(src[name], dst, name=name)
            data = dst.create_group("data")
            _copy_attrs(src["data"], data)
            data.attrs["total"] = sum(c.length for c in cuts)
            for cut in cuts:
                demo = src["data"][cut.source_demo]
                group = data.create_group(cut.name)
                _copy_rows(demo, group, cut, demo["actions"].shape[0], f"data/{cut.source_demo}")
                _copy_attrs(demo, group)
                group.attrs.update(
                    {
                        "num_samples": cut.length,
                        "zsbr_source_demo": cut.source_demo,
                        "zsbr_unit": unit,
                        "zsbr_segment_index": cut.segment_index,
                        "zsbr_source_start_step": cut.start,
                        "zsbr_source_end_step": cut.end,
                        "zsbr_score": cut.score,
                    }
                )
            masks = dst.create_group("mask")
            for name, members in src["mask"].items() if "mask" in src else ():
                if name == key or not isinstance(members, h5py.Dataset):
                    continue
                listed = {m.decode() if isinstance(m, bytes) else str(m) for m in np.atleast_1d(members[()])}
                mapped = masks.create_dataset(
                    name, data=np.array([c.name for c in cuts if c.source_demo in listed], dtype="S")
                )
                _copy_attrs(members, mapped)
            mask = masks.create_dataset(key, data=np.array([c.name for c in cuts], dtype="S"))
            mask.attrs.update(attrs)
    except (OSError, ValueError, TypeError, KeyError) as exc:  # h5py's errors
        raise ZsbrError(f"cannot cut {source} into {path.name} ({exc})") from exc


def _copy_attrs(src, dst) -> None:
    for name, value in src.attrs.items():
        dst.attrs[name] = value


def _copy_rows(src: h5py.Group, dst: h5py.Group, cut: Cut, length: int, where: str) -> None:
    """Every dataset under `src` (nested groups too) as its rows cut.start..cut.end; scalars whole."""
    for name, item in src.items():
        if isinstance(item, h5py.Group):
            group = dst.create_group(name)
            _copy_attrs(item, group)
            _copy_rows(item, group, cut, length, f"{where}/{name}")
        elif isinstance(item, h5py.Dataset):
            if item.ndim == 0:
                src.copy(item, dst, name=name)
                continue
            if item.shape[0] != length:
                raise ZsbrError(
                    f"{where}/{name} has {item.shape[0]} rows, not the demo's {length} steps: cannot cut it to steps"
                )
            options = {"compression": item.compression, "compression_opts": item.compression_opts}
            options = {**options, "shuffle": item.shuffle} if item.compression else {}
            cut_rows = dst.create_dataset(name, data=item[cut.start : cut.end + 1], **options)
            _copy_attrs(item, cut_rows)


def not_robomimic(dataset: str, formats: list[str]) -> ZsbrError:
    hint = (
        " (raw robosuite demo.hdf5 has no observations to train on: convert it with robomimic's "
        "dataset_states_to_obs.py and ingest that file)"
        if "robosuite_raw" in formats
        else ""
    )
    return ZsbrError(
        f"dataset {dataset!r} comes from {', '.join(formats)} source(s), not robomimic HDF5: --to robomimic "
        f"adds filter keys to (or, with --unit, cuts) a robomimic file{hint}; --to episodes or --to parquet "
        "export any dataset"
    )


def describe(sources: dict[str, Source], limit: int = 3) -> str:
    shown = [f"{s.uri} [{s.format}, {len(s.lengths)} episodes]" for s in list(sources.values())[:limit]]
    more = f" and {len(sources) - limit} more" if len(sources) > limit else ""
    return "; ".join(shown) + more


def file_demos(path: Path) -> dict[str, int]:
    """demo name -> length (its `actions`), in the file's demo order; refuses other HDF5 layouts."""
    source = RobomimicSource(path)
    try:
        if source.format != "robomimic":
            raise ZsbrError(
                f"{path}: a raw robosuite demo.hdf5 (data.attrs['env'], no env_args), not a robomimic HDF5: "
                "convert it with robomimic's dataset_states_to_obs.py first"
            )
        demos = {}
        for name in source.demos:
            group = source.file["data"][name]
            if "actions" not in group:
                raise ZsbrError(f"{path}: {name} has no 'actions' dataset")
            demos[name] = group["actions"].shape[0]
            samples = group.attrs.get("num_samples")
            if samples is not None and int(samples) != demos[name]:
                raise ZsbrError(f"{path}: {name} has num_samples {int(samples)} but {demos[name]} actions")
        return demos
    finally:
        source.close()


def match_source(path: Path, demos: dict[str, int], sources: dict[str, Source], dataset: str) -> str:
    """The one robomimic source of the dataset whose demos (names and lengths) the file holds."""
    matches = [s.uri for s in sources.values() if s.format == "robomimic" and s.lengths == demos]
    if len(matches) == 1:
        return matches[0]
    if not matches:
        raise ZsbrError(
            f"{path}: its demos are those of none of dataset {dataset!r}'s {len(sources)} sources "
            f"({describe(sources)}): pass the file that was ingested"
        )
    raise ZsbrError(
        f"{path}: its demos match {len(matches)} sources of dataset {dataset!r} ({', '.join(matches)}): "
        "pass one of those paths as --source"
    )


def check_demos(path: Path, demos: dict[str, int], source: Source, dataset: str) -> None:
    where = f"{path}: its demos are not dataset {dataset!r}'s episodes from {source.uri}"
    missing = [d for d in source.lengths if d not in demos]
    extra = [d for d in demos if d not in source.lengths]
    if missing or extra:
        parts = [f"{len(missing)} episode(s) missing from the file (e.g. {missing[0]})"] if missing else []
        parts += [f"{len(extra)} demo(s) not in the dataset (e.g. {extra[0]})"] if extra else []
        raise ZsbrError(f"{where}: {', '.join(parts)}")
    differ = [d for d in demos if demos[d] != source.lengths[d]]
    if differ:
        d = differ[0]
        raise ZsbrError(
            f"{where}: {len(differ)} demo(s) differ in length (e.g. {d}: {demos[d]} steps in the file, "
            f"{source.lengths[d]} ingested)"
        )


def mask_members(export: RetrievalExport, uri: str, order: list[str], key: str) -> dict[str, list[str]]:
    """key -> retrieved demo names, key_failure -> the other scored demos of the source; file order."""
    rows = [
        r
        for r in export.rows.select(["source_uri", "source_episode", "retrieved"]).to_pylist()
        if r["source_uri"] == uri
    ]
    if not rows:
        raise ZsbrError(
            f"no retrievals for task {export.task.name!r} on the episodes of {uri} (dataset "
            f"{export.decisions.dataset!r}): run the retrieval first"
        )
    retrieved = {r["source_episode"] for r in rows if r["retrieved"]}
    failed = {r["source_episode"] for r in rows if not r["retrieved"]}
    return {key: [d for d in order if d in retrieved], f"{key}_failure": [d for d in order if d in failed]}


def mask_attrs(export: RetrievalExport, uri: str) -> dict:
    attrs = {"zsbr": json.dumps({**export.provenance(), "source_uri": uri}), "is_tiny_random": export.is_tiny_random}
    if export.is_tiny_random:
        attrs["warning"] = TINY_WARNING
    return attrs


def write_masks(path: Path, masks: dict[str, list[str]], attrs: dict) -> None:
    """Replace (or add) the masks in an HDF5 file, each with the same attributes."""
    try:
        with h5py.File(path, "r+") as file:
            group = file.require_group("mask")
            for key, names in masks.items():
                if key in group:
                    del group[key]
                mask = group.create_dataset(key, data=np.array(names, dtype="S"))
                for name, value in attrs.items():
                    mask.attrs[name] = value
    except (OSError, ValueError, TypeError) as exc:  # h5py's errors
        raise ZsbrError(f"cannot write the masks ({exc})") from exc
