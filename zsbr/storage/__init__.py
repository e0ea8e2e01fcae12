"""The storage layer: the warehouse on disk, DuckDB access, table contracts, migrations, locks
and the vector files of the embedding cache.

It sits at the bottom of zsbr: nothing here imports from a layer above (tests/test_layering.py).
"""
