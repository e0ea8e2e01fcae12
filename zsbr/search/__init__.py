"""Search the embedding cache by text, by a detection query or by a frame (`zsbr search`), through
approximate indexes built once and kept current (`zsbr index`); no image model runs."""

from zsbr.search.search import SearchRequest, SearchResult, run_search

__all__ = ["SearchRequest", "SearchResult", "run_search"]
