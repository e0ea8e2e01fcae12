"""The embedding cache: detector candidates, crop and whole-frame CLIP embeddings, once per frame.

    run_embed(warehouse, EmbedConfig(dataset=...))      cache what the config asks for
    fill_missing_crops(warehouse, requests)             crops a task's retrieval reports missing

Structure (clip-retrieval's): reader.py plans what is missing and streams those frames,
mapper.py runs the models on a batch, writer.py commits in short background transactions.
"""

from zsbr.embed.config import EmbedConfig
from zsbr.embed.fill import FillSummary, fill_missing_crops
from zsbr.embed.job import EmbedSummary, run_embed

__all__ = ["EmbedConfig", "EmbedSummary", "FillSummary", "fill_missing_crops", "run_embed"]
