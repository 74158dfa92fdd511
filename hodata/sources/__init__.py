"""Dataset sources, one module each; ``SOURCES`` maps the ``--dataset`` name to its class."""

from __future__ import annotations

from hodata.sources.base import FilterOutcome, Preset, Source
from hodata.sources.dexycb import DexYCB

SOURCES: dict[str, type[Source]] = {cls.name: cls for cls in (DexYCB,)}

__all__ = ["SOURCES", "Source", "Preset", "FilterOutcome"]
