"""Trace sources: rollouts recorded elsewhere, imported as the project's shards.

One file per source format, each registering itself (:func:`~earlywarn.sources.base.register_source`);
this module is the registry: the import lines below are its entries, in order.
:mod:`earlywarn.sources.importer` turns a source into an imported shard (``docs/external.md``).
"""
from earlywarn.sources.base import SOURCES, SourceEpisode, SourceError, SourceFormat, register_source, source_format  # noqa: F401

from earlywarn.sources import actprobe_jsonl, actprobe_pkl, native  # noqa: E402,F401  (the registry entries)
