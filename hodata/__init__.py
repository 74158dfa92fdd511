"""hodata: hand-object reconstruction datasets in one sharded WebDataset format."""

__version__ = "0.1.0"
