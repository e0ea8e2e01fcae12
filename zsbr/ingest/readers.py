"""The reader of a source's format, opened, and the source's id (what its partition is named by)."""

from __future__ import annotations

from pathlib import Path

from zsbr.ingest.config import IngestConfig
from zsbr.ingest.writer import source_id_for


def open_reader(config: IngestConfig):
    """(reader, source id) of `config`'s source; the reader is closed by whoever opened it."""
    path = Path(config.path)
    if config.format == "robomimic":
        from zsbr.ingest.robomimic import RobomimicSource

        return RobomimicSource(path, png_level=config.png_level), source_id_for(path, path.stem)
    if config.format == "lerobot":
        from zsbr.frames import FrameSelection
        from zsbr.ingest.lerobot import LeRobotSource

        selection = FrameSelection.parse(config.frames, "--frames")
        reader = LeRobotSource(path, selection, config.camera, config.skip_missing_videos, config.png_level)
        return reader, source_id_for(path, path.resolve().name)
    from zsbr.ingest.rlds import RldsSource

    reader = RldsSource(path, split=config.split)
    name = f"{reader.builder.name}_{reader.builder.version}_{config.split}"
    return reader, source_id_for(reader.directory, name)
