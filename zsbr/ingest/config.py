"""IngestConfig: one source to ingest (format, path, dataset and the format's options), checked on
construction and saved in the partition's _SOURCE.json; its option fields are `zsbr ingest`'s flags."""

from __future__ import annotations

from dataclasses import dataclass

from zsbr.errors import ZsbrError
from zsbr.flags import option
from zsbr.storage.warehouse import check_identifier

FORMATS = ("robomimic", "rlds", "lerobot")


@dataclass(frozen=True)
class IngestConfig:
    """One source to ingest; saved in the partition's _SOURCE.json."""

    format: str  # robomimic (also raw robosuite demo.hdf5) | rlds | lerobot: the CLI's subcommand
    path: str  # the source file or directory: the CLI's positional FILE / DIR
    dataset: str = option(help="dataset name in the warehouse")
    split: str = option("train", help="RLDS split (default %(default)s)")
    episode_prefix: str = option(
        "", help="prefix for episode ids, to keep several sources of one dataset apart (default: none)"
    )
    png_level: int = option(
        0, help="zlib level of encoded PNG frames (default %(default)s: Parquet's zstd compresses them)"
    )
    frames: str = option(
        "last",
        help="LeRobot: steps that get frames rows, embed's rule: last, stride:N, all, steps:I,J (default %(default)s)",
    )
    camera: str = option(
        "", help="LeRobot: one image / video feature, e.g. observation.images.top (default: every camera)"
    )
    skip_missing_videos: bool = option(
        False, help="LeRobot: ingest episodes whose MP4 is missing, without their frames"
    )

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
