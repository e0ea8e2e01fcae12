"""Benchmark the vector index of `zsbr search` (zsbr.search.ann) against exact search, at 10^6 and
10^7 vectors on this machine.

The vectors are synthetic but clustered as a robot dataset's CLIP embeddings are: scenes (1,000
directions around a shared mean, as real embeddings sit in a cone), episodes of 250 frames around
a point near their scene, frames close to their episode's point; the queries are text-like (near
a scene, far from every frame: cosine ~0.5, as CLIP text-image pairs score). They are written as a
vector file of the cache's own format (fp16 by default: 10 GB at 10^7 x 512) and read through
zsbr.storage.vectors.VectorFile, as a search reads them.

For each size, in one run:
  build    the index as `zsbr index` builds it (the same plan, training sample and batches): seconds,
           bytes on disk;
  index    per query: the index's candidates (zsbr.search.ann.rerank_depth of them) re-ranked exactly
           over the memory-mapped vector file, as the engine does (less its DuckDB row lookup,
           which bench/search.py does not measure); p50/p95 latency after WARM_UP untimed queries,
           recall@10 against exact, at the plan's nprobe, at half it, and with twice the candidates; resident memory added while searching, measured in
           a fresh process that maps the index and the vectors;
  exact    the brute-force top-10 over the same file, one query at a time: p50 latency and memory.

    .venv/bin/python bench/search.py [--sizes 1000000,10000000] [--queries 200] [--dir DIR] [--baseline REV]

(10^7 writes a 10 GB vector file under --dir and takes about half an hour on 2 cores.)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.baseline import add_baseline_argument, compare_args  # noqa: E402
from zsbr.entry import entry_point  # noqa: E402
from zsbr.search import ann  # noqa: E402
from zsbr.storage import vectors  # noqa: E402

OUT = ROOT / "bench" / "out"
DIM, SCENES, EPISODE_FRAMES = 512, 1_000, 250
CHUNK = 250_000  # vectors generated (and exact-scored) at a time
K = 10
WARM_UP = 20  # queries run before the timed ones


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def _basis(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return _unit(rng.standard_normal(DIM)), _unit(rng.standard_normal((SCENES, DIM)))


def chunk_vectors(start: int, m: int, seed: int = 0) -> np.ndarray:
    """Vectors start .. start + m (episodes of EPISODE_FRAMES consecutive ids)."""
    common, scenes = _basis(seed)
    rng = np.random.default_rng([seed, start])
    episodes = np.arange(start, start + m) // EPISODE_FRAMES
    first = episodes[0]
    episode_rng = [np.random.default_rng([seed, 1, int(e)]) for e in range(first, episodes[-1] + 1)]
    points = np.stack([scenes[r.integers(SCENES)] + 0.5 * _unit(r.standard_normal(DIM)) for r in episode_rng])
    x = 0.5 * common + points[episodes - first] + 0.35 * _unit(rng.standard_normal((m, DIM)))
    return _unit(x)


def text_queries(n: int, seed: int = 0) -> np.ndarray:
    common, scenes = _basis()
    rng = np.random.default_rng([seed, 2])
    return _unit(0.3 * common + scenes[rng.integers(SCENES, size=n)] + 1.0 * _unit(rng.standard_normal((n, DIM))))


def write_vectors(path: Path, n: int, dtype: str) -> float:
    began = time.perf_counter()
    with open(path, "wb") as out:
        for start in range(0, n, CHUNK):
            out.write(vectors.encode(chunk_vectors(start, min(CHUNK, n - start)), dtype))
    return time.perf_counter() - began


def exact_top(vector_file: vectors.VectorFile, queries: np.ndarray) -> np.ndarray:
    """[len(queries), K] ids of the exact top-K, all queries in one pass over the file."""
    best_ids = np.zeros((len(queries), 0), np.int64)
    best_scores = np.zeros((len(queries), 0), np.float32)
    for start in range(0, vector_file.count, CHUNK):
        ids = np.arange(start, min(start + CHUNK, vector_file.count))
        scores = vector_file.dot(ids, queries.T).T  # [q, chunk]
        at = np.argpartition(-scores, K, axis=1)[:, :K]
        best_ids = np.hstack([best_ids, ids[at]])
        best_scores = np.hstack([best_scores, np.take_along_axis(scores, at, 1)])
        keep = np.argsort(-best_scores, axis=1)[:, :K]
        best_ids, best_scores = np.take_along_axis(best_ids, keep, 1), np.take_along_axis(best_scores, keep, 1)
    return best_ids


def build(vector_file: vectors.VectorFile, path: Path) -> dict:
    """The index as zsbr.search.indexes.update_index builds it."""
    began = time.perf_counter()
    plan = ann.IndexPlan.for_size(vector_file.count, vector_file.dim)
    sample = np.sort(
        np.random.default_rng(0).choice(vector_file.count, min(vector_file.count, plan.train_size), replace=False)
    )
    index = ann.train(vector_file.rows(sample), plan)
    trained = time.perf_counter()
    for start in range(0, vector_file.count, 65_536):
        ids = np.arange(start, min(start + 65_536, vector_file.count))
        ann.add(index, vector_file.rows(ids), ids)
    ann.save(index, path)
    return {
        "factory": plan.factory,
        "nprobe": plan.nprobe,
        "train_s": trained - began,
        "build_s": time.perf_counter() - began,
        "index_bytes": path.stat().st_size,
    }


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def search_phase(args) -> dict:
    """Run in a fresh process: map the index and the vectors, answer the queries, report."""
    vector_file = vectors.VectorFile(Path(args.vectors), args.dtype, DIM, args.count)
    queries = text_queries(args.queries)
    truth = np.load(args.truth)
    base = _rss()
    index = ann.load(Path(args.index), mapped=True)
    out, depth = {}, ann.rerank_depth(args.count)
    for q in text_queries(WARM_UP, seed=1):  # untimed: the index's and the vectors' pages come into memory
        ann.search(index, q, depth, args.nprobe)
    for nprobe, rerank in ((args.nprobe, depth), (args.nprobe // 2, depth), (args.nprobe, 2 * depth)):
        latencies, recalls, peak = [], [], 0
        for q, true_ids in zip(queries, truth):
            began = time.perf_counter()
            ids, _ = ann.search(index, q, rerank, nprobe)
            ids = np.sort(ids)
            top = ids[np.argsort(-vector_file.dot(ids, q), kind="stable")[:K]]
            latencies.append(time.perf_counter() - began)
            recalls.append(len(set(top.tolist()) & set(true_ids.tolist())) / K)
            peak = max(peak, _rss())
        out[f"nprobe_{nprobe}_rerank_{rerank}"] = {
            "recall_at_10": float(np.mean(recalls)),
            "p50_ms": 1e3 * float(np.percentile(latencies, 50)),
            "p95_ms": 1e3 * float(np.percentile(latencies, 95)),
            "rss_added_mb": (peak - base) / 2**20,
        }
    del index
    base, latencies = _rss(), []
    for q in queries[: args.exact_queries]:
        began = time.perf_counter()
        exact_top(vector_file, q[None, :])
        latencies.append(time.perf_counter() - began)
    out["exact"] = {
        "p50_ms": 1e3 * float(np.percentile(latencies, 50)),
        "queries": len(latencies),
        "rss_added_mb": (_rss() - base) / 2**20,
    }
    return out


def run_size(n: int, args) -> dict:
    work = Path(args.dir) / f"n{n}"
    work.mkdir(parents=True, exist_ok=True)
    vectors_path, index_path, truth_path = work / f"vectors-{args.dtype}.bin", work / "index.faiss", work / "truth.npy"
    result = {"vectors": n, "dtype": args.dtype, "vector_bytes": n * vectors.row_bytes(args.dtype, DIM)}
    if not vectors_path.is_file() or vectors_path.stat().st_size != result["vector_bytes"]:
        result["generate_s"] = write_vectors(vectors_path, n, args.dtype)
    vector_file = vectors.VectorFile(vectors_path, args.dtype, DIM, n)
    began = time.perf_counter()
    np.save(truth_path, exact_top(vector_file, text_queries(args.queries)))
    result["truth_s"] = time.perf_counter() - began
    result.update(build(vector_file, index_path))
    print(json.dumps(result), flush=True)
    command = [
        sys.executable,
        __file__,
        "--phase",
        "search",
        "--vectors",
        str(vectors_path),
        "--index",
        str(index_path),
        "--truth",
        str(truth_path),
        "--count",
        str(n),
        "--dtype",
        args.dtype,
        "--nprobe",
        str(result["nprobe"]),
        "--queries",
        str(args.queries),
        "--exact-queries",
        str(args.exact_queries),
    ]
    result.update(
        json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
    )
    return result


def _table(results: list[dict]) -> str:
    lines = [
        "| vectors | index | build | on disk | nprobe, re-ranked | recall@10 | p50 | p95 | memory searching | exact p50 | exact memory |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        for key in (k for k in r if k.startswith("nprobe_")):
            s = r[key]
            lines.append(
                f"| {r['vectors']:,} | {r['factory']} | {r['build_s']:.0f} s | {r['index_bytes'] / 2**20:.0f} MB | "
                f"{key[7:].replace('_rerank_', ', ')} | {s['recall_at_10']:.3f} | {s['p50_ms']:.1f} ms | {s['p95_ms']:.1f} ms | "
                f"+{s['rss_added_mb']:.0f} MB | {r['exact']['p50_ms']:.0f} ms | +{r['exact']['rss_added_mb']:.0f} MB |"
            )
    return "\n".join(lines)


def figures(sizes: list[int]) -> list:
    """The figures --baseline compares (bench/baseline.py): at each size, the plan's own nprobe."""

    def at(n, get):
        def value(result):
            found = [r for r in result["results"] if r["vectors"] == n]
            if not found:
                return None
            plan = next(v for k, v in found[0].items() if k.startswith("nprobe_"))  # the first: the plan's
            return get(found[0], plan)

        return value

    return [
        row
        for n in sizes
        for row in (
            (f"{n:,}: recall@10", at(n, lambda r, s: s["recall_at_10"]), "{:.3f}"),
            (f"{n:,}: p95 (ms)", at(n, lambda r, s: s["p95_ms"]), "{:.1f}"),
            (f"{n:,}: build (s)", at(n, lambda r, s: r["build_s"]), "{:.0f}"),
            (f"{n:,}: index on disk (MB)", at(n, lambda r, s: r["index_bytes"] / 2**20), "{:.0f}"),
            (f"{n:,}: exact p50 (ms)", at(n, lambda r, s: r["exact"]["p50_ms"]), "{:.0f}"),
        )
    ]


@entry_point("bench/search.py")
def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1000000,10000000")
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--exact-queries", type=int, default=5)
    parser.add_argument("--dtype", default="fp16", choices=sorted(vectors.DTYPES))
    parser.add_argument(
        "--dir", default=str(ROOT / "bench" / "out" / "search"), help="where the vectors and indexes go"
    )
    parser.add_argument("--phase", default="all", choices=("all", "search"), help=argparse.SUPPRESS)
    for name in ("--vectors", "--index", "--truth"):
        parser.add_argument(name, help=argparse.SUPPRESS)
    parser.add_argument("--count", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--nprobe", type=int, help=argparse.SUPPRESS)
    add_baseline_argument(parser)
    args = parser.parse_args()
    if args.baseline:
        sizes = [int(n) for n in args.sizes.split(",")]
        return compare_args(__file__, args, None, figures(sizes), "bench/out/search.json")
    if args.phase == "search":
        print(json.dumps(search_phase(args)))
        return 0
    results = [run_size(int(n), args) for n in args.sizes.split(",")]
    OUT.mkdir(parents=True, exist_ok=True)
    record = {"machine": platform.node(), "cpus": os.cpu_count(), "load": os.getloadavg(), "results": results}
    (OUT / "search.json").write_text(json.dumps(record, indent=2))
    print(_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
