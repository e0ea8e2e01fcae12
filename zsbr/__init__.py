"""zsbr: zero-shot text behavior retrieval over offline robot datasets."""

__version__ = "0.1.0"
