"""IngestConfig: one source to ingest (format, path, dataset and the format's options), checked on
construction and saved in the partition's _SOURCE.json."""

from __future__ import annotations

from dataclasses import dataclass

from zsbr.errors import ZsbrError
from zsbr.storage.warehouse import check_identifier

FORMATS = ("robomimic", "rlds", "lerobot")


@dataclass(frozen=True)
class IngestConfig:
    """One source to ingest; saved in the partition's _SOURCE.json."""

    format: str  # robomimic (also raw robosuite demo.hdf5) | rlds | lerobot
    path: str
    dataset: str
    split: str = "train"  # RLDS split
    episode_prefix: str = ""  # prepended to episode ids, to keep several sources of one dataset apart
    png_level: int = 0  # zlib level of encoded PNG frames (0: Parquet's zstd compresses them)
    frames: str = "last"  # LeRobot: steps that get frames rows, embed's rule (last | stride:N | all | steps:I,J)
    camera: str = ""  # LeRobot: one image / video feature (key or short name); empty: every camera
    skip_missing_videos: bool = False  # LeRobot: ingest episodes whose MP4 is missing without their frames

    def __post_init__(self):
        if self.format not in FORMATS:
            raise ZsbrError(f"unknown source format {self.format!r} (expected one of {FORMATS})")
        check_identifier(self.dataset, "dataset name")
        if self.episode_prefix and not all(c.isalnum() or c in "_-." for c in self.episode_prefix):
            raise ZsbrError(f"episode prefix {self.episode_prefix!r}: use letters, digits, _ - .")
        if not 0 <= self.png_level <= 9:
            raise ZsbrError(f"png level {self.png_level} is not in 0..9")
        if self.format == "lerobot":
            from zsbr.frames import FrameSelection

            FrameSelection.parse(self.frames, "--frames")
        elif (self.frames, self.camera, self.skip_missing_videos) != ("last", "", False):
            raise ZsbrError("frames, camera and skip_missing_videos are options of the lerobot format only")
