"""`zsbr search TEXT --dataset D` (also --detect, --like, --episodes) and `zsbr index`."""

from __future__ import annotations

from zsbr.config import config_fields
from zsbr.flags import add_flags
from zsbr.search.search import SearchRequest


def register(subparsers, common) -> None:
    search = subparsers.add_parser(
        "search",
        parents=[common],
        help="rank a dataset's frames by text, a detection query, or likeness to a frame (cache only)",
    )
    add_flags(search, SearchRequest)
    how = search.add_mutually_exclusive_group()
    how.add_argument(
        "--detect",
        action="store_true",
        help="QUERY is an object: rank candidate boxes by the detector's own score for it",
    )
    how.add_argument("--like", action="store_true", help="QUERY is EPISODE:STEP[:CAMERA]: frames that look like it")
    search.add_argument(
        "--episodes",
        action="store_true",
        help="rank episodes (each by its best frame, and when in it) instead of frames",
    )
    search.add_argument("--no-save", action="store_true", help="print the hits without writing searches/search_hits")
    search.set_defaults(func=run_search)

    index = subparsers.add_parser(
        "index",
        parents=[common],
        help="build or update the approximate vector indexes of the cache (searches use them)",
    )
    index.add_argument("--rebuild", action="store_true", help="train every index afresh instead of adding new vectors")
    index.add_argument(
        "--min-vectors",
        type=int,
        default=None,
        help="build no index under this many vectors: exact search is faster there (default 262144)",
    )
    index.set_defaults(func=run_index)


def run_search(args) -> int:
    from zsbr.search.search import run_search as search
    from zsbr.storage.warehouse import Warehouse

    mode = "detect" if args.detect else "like" if args.like else "text"
    request = SearchRequest(
        **config_fields(SearchRequest, args), mode=mode, unit="episode" if args.episodes else "frame"
    )
    print(search(Warehouse(args.warehouse), request, save=not args.no_save))
    return 0


def run_index(args) -> int:
    from zsbr.search.indexes import MIN_VECTORS, update_all
    from zsbr.storage.warehouse import Warehouse

    updates = update_all(
        Warehouse(args.warehouse),
        rebuild=args.rebuild,
        min_vectors=MIN_VECTORS if args.min_vectors is None else args.min_vectors,
    )
    for update in updates:
        print(update)
    built = sum(u.action in ("built", "updated") for u in updates)
    print(f"{built} index(es) written, {len(updates) - built} unchanged, of {len(updates)} vector file(s)")
    return 0
