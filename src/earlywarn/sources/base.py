"""What a trace source is: one registered reader per source format, yielding episodes.

A *source* is rollouts recorded elsewhere (a released data set, a lab robot, another
simulator): per episode an id, a task, the outcome and optionally a failure time and kind; per
step named features and optionally hidden states per site. A format reader (one file per
format in this package, registered with :func:`register_source`) turns the files of one
source into :class:`SourceEpisode` objects; :mod:`earlywarn.sources.importer` checks them all
and writes the project's shard (``docs/external.md``).

Every problem is a :class:`SourceError` whose message is one line naming the file and the
episode (or the pickle's global).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Mapping

import numpy as np


class SourceError(ValueError):
    """A source file cannot be imported. ``str(err)`` is one line naming the file and the
    episode or global."""


@dataclass
class SourceEpisode:
    """One episode as a source gives it.

    file : the source file it came from (for error messages and provenance).
    task : the task's name in the source (a string; ``task_id`` is assigned by the importer
        from the source's task order unless the reader gives one).
    source_id : the episode's id in the source (unique within its task).
    success : the outcome.
    length : the number of steps the source declares (checked against the steps).
    features : {name: (T,) float array} of per-step features (T = the steps given).
    hidden : {site: (T, d) float array} of per-step hidden states (may be empty).
    failure_t, failure_kind : the failure's step and kind where the source gives them (None:
        outcome only).
    """

    file: Path
    task: str
    source_id: str
    success: bool
    length: int
    features: Mapping[str, np.ndarray]
    hidden: Mapping[str, np.ndarray] = field(default_factory=dict)
    instruction: str = ""
    seed: int = 0
    task_id: int | None = None
    failure_t: int | None = None
    failure_kind: str | None = None

    def where(self) -> str:
        return f"{self.file}: episode {self.source_id!r} of task {self.task!r}"


@dataclass(frozen=True)
class SourceFormat:
    """A registered source format: ``files(path)`` lists the files it reads (sorted; what the
    import rule declares as inputs), ``read(path)`` yields the episodes, ``policy`` names the
    policy the released rollouts are of (a collection may override it), ``description`` says
    what the format is (docs)."""

    name: str
    files: Callable[[Path], list[Path]]
    read: Callable[[Path], Iterator[SourceEpisode]]
    description: str = ""


#: every source format by name, in registration order (the config's ``source.format`` values)
SOURCES: dict[str, SourceFormat] = {}


def register_source(name: str, files, read, description: str = "") -> SourceFormat:
    """Add a source format (see :class:`SourceFormat`); returns it."""
    if not name or name in SOURCES:
        raise ValueError(f"source: format {name!r} is empty or already registered")
    fmt = SourceFormat(name, files, read, description)
    SOURCES[name] = fmt
    return fmt


def source_format(name: str) -> SourceFormat:
    if name not in SOURCES:
        raise SourceError(f"source: format {name!r} is not registered (allowed values: {', '.join(SOURCES)})")
    return SOURCES[name]


def need_dir(path: Path, what: str) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise SourceError(f"source: {path} is not a directory ({what})")
    return path
