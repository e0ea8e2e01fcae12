"""`zsbr export`'s settings: which retrieval, in which format, to where; validated on construction."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.flags import option
from zsbr.storage.warehouse import check_identifier

FORMATS = ("robomimic", "episodes", "parquet")
EPISODES_SUFFIXES = (".json", ".csv")
UNITS = ("episode", "segment", "prefix")  # what is exported: whole episodes, or the task's segments rows
MASK_SUFFIXES = {"episode": "", "segment": "_segments", "prefix": "_prefixes"}


@dataclass(frozen=True)
class ExportConfig:
    task: str = option(positional=True, help="the retrieval task whose decisions are written")
    dataset: str = option(help="the dataset it was retrieved over")
    to: str  # robomimic (the source HDF5 with filter keys) | episodes (JSON / CSV) | parquet
    out: str | None = None  # the file to write; none with --in-place
    source: str | None = option(
        None, metavar="FILE", help="robomimic: the source HDF5 where it is now (moved, or one of several sources)"
    )
    in_place: bool = option(False, help="robomimic: add the masks to the source file itself")
    unit: str = option(
        "episode",
        choices=UNITS,
        help="episode (default): the retrieval's episodes; segment | prefix: the task's segments rows of that "
        "unit (`zsbr retrieve TASK --dataset D --unit segment`): robomimic, a copy cut to one demo per segment; "
        "episodes, LeRobot keep ranges; parquet, one row per segment",
    )

    def __post_init__(self):
        check_identifier(self.task, "task name")
        check_identifier(self.dataset, "dataset name")
        if self.to not in FORMATS:
            raise ZsbrError(f"--to {self.to!r}: expected one of {', '.join(FORMATS)}")
        if self.to != "robomimic" and (self.source or self.in_place):
            raise ZsbrError(f"--source and --in-place go with --to robomimic only, not --to {self.to}")
        if self.in_place and self.out:
            raise ZsbrError(f"--in-place writes into the source file: leave out the output path {self.out}")
        if not self.in_place and not self.out:
            hint = " (or --in-place)" if self.to == "robomimic" else ""
            raise ZsbrError(f"--to {self.to} needs an output file{hint}")
        if self.to == "episodes" and Path(self.out).suffix.lower() not in EPISODES_SUFFIXES:
            raise ZsbrError(f"--to episodes writes .json or .csv, not {self.out}")
        if self.out and Path(self.out).is_dir():
            raise ZsbrError(f"{self.out} is a directory: name the file to write")
        if self.unit not in UNITS:
            raise ZsbrError(f"--unit {self.unit!r}: expected one of {', '.join(UNITS)}")
        if self.in_place and self.unit != "episode":
            raise ZsbrError(
                f"--unit {self.unit} writes a new file of cut demos, never into the source: leave out --in-place "
                "and name the output file"
            )

    @property
    def mask_key(self) -> str:
        """robomimic filter key of the retrieved demos (`<mask_key>_failure` holds the rest), or with
        --unit segment|prefix of every cut demo: `zsbr_<task>_segments`, `zsbr_<task>_prefixes`."""
        return f"zsbr_{self.task}{MASK_SUFFIXES[self.unit]}"
