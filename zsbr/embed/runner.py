"""The sequential runner: reader -> mapper -> writer over a plan, with a frames/s progress bar."""

from __future__ import annotations

from tqdm import tqdm

from zsbr.embed.reader import read_batches
from zsbr.embed.writer import CacheWriter


def drive(con, plan, mapper, batch_size: int, desc: str, progress: bool = True) -> dict[str, int]:
    """Run `mapper` over every planned frame, committing each batch; returns rows written per table."""
    writer = CacheWriter(con)
    with tqdm(total=plan.num_rows, unit="frame", desc=desc, disable=not progress) as bar:
        for batch in read_batches(con, plan, batch_size):
            writer.write(mapper(batch))
            bar.update(len(batch))
    return writer.counts
