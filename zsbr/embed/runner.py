"""The sequential runner: reader -> mapper -> writer over a plan, with a frames/s progress bar."""

from __future__ import annotations

from tqdm import tqdm

from zsbr.embed.reader import read_batches
from zsbr.embed.writer import CacheWriter
from zsbr.storage.warehouse import Warehouse


def drive(
    warehouse: Warehouse,
    plan,
    mapper,
    batch_size: int,
    desc: str,
    progress: bool = True,
    vector_dtype: str | None = None,
) -> dict[str, int]:
    """Run `mapper` over every planned frame, committing as it goes; returns rows written per table.

    The progress bar counts committed frames: what another shell's query can already see.
    """
    with tqdm(total=plan.num_rows, unit="frame", desc=desc, disable=not progress) as bar:
        with CacheWriter(warehouse, on_commit=bar.update, vector_dtype=vector_dtype) as writer:
            for batch in read_batches(warehouse, plan, batch_size):
                writer.write(mapper(batch), len(batch))
    return writer.counts
