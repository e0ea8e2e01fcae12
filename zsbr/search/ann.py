"""Approximate inner-product search over one set of cache vectors, with faiss.

An index is an inverted file (IVF: vectors grouped by their nearest of `nlist` centroids, found
through a small HNSW graph over the centroids) of product-quantised codes (PQ: 64 bytes a vector
at 512-d, a sixteenth of fp32), whose ids are the cache's vector ids. A search visits the
`nprobe` lists nearest the query, ranks their codes, and hands the best candidates back for an
exact re-ranking over the stored vectors (zsbr.search.engine): the codes only choose candidates,
every score a user sees is exact.

Why faiss (not usearch's HNSW): at 10^7 vectors the PQ codes take 0.7 GB where an HNSW graph
over int8 vectors takes 6 GB; an IVF index is trained once on a sample and then takes appends in
the cache's own id order (`add`), and it is read memory-mapped (IO_FLAG_MMAP) so a search pages in
only the lists it visits. bench/search.py measures recall, latency, build time and size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TRAIN_PER_LIST = 40  # training vectors per centroid (faiss warns under 39)
KMEANS_ITERATIONS = 10  # faiss's default is 25: 2.5x the training time for little recall on IVF
ADD_BATCH = 65_536


def _faiss():
    import faiss  # the search extra (a missing one is told by zsbr.extras)

    return faiss


@dataclass(frozen=True)
class IndexPlan:
    """The shape of an index for `count` vectors of `dim` values."""

    nlist: int
    dim: int  # the vectors' size padded to a multiple of 8 (zeros change no inner product)
    nprobe: int

    @classmethod
    def for_size(cls, count: int, dim: int) -> IndexPlan:
        # ~sqrt(N) lists, a power of two, with TRAIN_PER_LIST vectors each to train on at least;
        # PQ codes of one byte per 8 values (per 2 for small models' vectors, under 256 values,
        # where 8 values to a byte ranks too coarsely to hand the right candidates over)
        lists = min(2 ** round(math.log2(max(count, 1)) / 2), count // TRAIN_PER_LIST, 65_536)
        nlist = 2 ** max(0, math.floor(math.log2(max(lists, 1))))
        return cls(nlist=nlist, dim=-(-dim // 8) * 8, nprobe=min(nlist, max(64, nlist // 32)))

    @property
    def train_size(self) -> int:
        """Vectors to train on: enough for the lists and for the 256 codes of each PQ byte."""
        return max(TRAIN_PER_LIST * self.nlist, TRAIN_PER_LIST * 256)

    @property
    def factory(self) -> str:
        return f"IVF{self.nlist}_HNSW32,PQ{self.dim // (8 if self.dim >= 256 else 2)}"


def rerank_depth(count: int) -> int:
    """Candidates to re-rank exactly out of an index of `count` vectors: ~1 in 2,500, 1,024 to 8,192.
    Denser data needs more (bench/search.py: recall@10 0.99 at 10^6 with 1,024, 0.91 at 10^7 with
    1,024 and 0.99 with 4,096)."""
    return min(8_192, max(1_024, count // 2_500))


def padded(vectors: np.ndarray, dim: int) -> np.ndarray:
    """Rows zero-padded to `dim` values (an inner product is unchanged by zeros)."""
    vectors = np.ascontiguousarray(vectors, dtype=np.float32)
    if vectors.shape[1] == dim:
        return vectors
    out = np.zeros((len(vectors), dim), np.float32)
    out[:, : vectors.shape[1]] = vectors
    return out


def train(sample: np.ndarray, plan: IndexPlan):
    """An empty index trained on `sample` [n, <= plan.dim] (inner product)."""
    faiss = _faiss()
    index = faiss.index_factory(plan.dim, plan.factory, faiss.METRIC_INNER_PRODUCT)
    ivf = faiss.downcast_index(faiss.extract_index_ivf(index))  # the IndexIVFPQ itself
    ivf.cp.niter = ivf.pq.cp.niter = KMEANS_ITERATIONS
    # polysemous codes (for Hamming pre-filtering, which zsbr does not use) cost 20x the training
    ivf.do_polysemous_training = False
    index.train(padded(sample, plan.dim))
    ivf.nprobe = plan.nprobe
    return index


def add(index, vectors: np.ndarray, ids: np.ndarray) -> None:
    """Add rows with their vector ids."""
    index.add_with_ids(padded(vectors, index.d), np.ascontiguousarray(ids, dtype=np.int64))


def save(index, path: Path) -> None:
    _faiss().write_index(index, str(path))


def load(path: Path, mapped: bool = True):
    """An index from its file; `mapped`: its lists memory-mapped (a search pages in what it visits)."""
    faiss = _faiss()
    return faiss.read_index(str(path), faiss.IO_FLAG_MMAP if mapped else 0)


def search(
    index, query: np.ndarray, k: int, nprobe: int, allowed: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(ids, approximate scores) of the k best vectors for one query, best first; `allowed`: a
    sorted array of the only ids that may be returned (others are skipped while scanning)."""
    faiss = _faiss()
    params = faiss.SearchParametersIVF(nprobe=nprobe)
    # the HNSW graph over the centroids must look at least as wide as the lists wanted
    params.quantizer_params = faiss.SearchParametersHNSW(efSearch=max(2 * nprobe, 64))
    if allowed is not None:
        selector = faiss.IDSelectorBatch(len(allowed), faiss.swig_ptr(np.ascontiguousarray(allowed, dtype=np.int64)))
        params.sel = selector
    scores, ids = index.search(padded(query[None, :], index.d), k, params=params)
    keep = ids[0] >= 0
    return ids[0][keep], scores[0][keep]
