"""Many shards read together: concatenated episodes/steps with global row offsets.

A :class:`TraceSet` holds the (small) ``episodes`` and ``steps`` tables of several shards and
gives per-layer access to the (large) activations without ever loading a whole layer, let
alone all layers, into memory.

Global rows: shard ``i`` owns global rows ``offsets[i] .. offsets[i] + n_rows_i - 1``; the
``steps`` table carries ``grow`` (global row), ``shard`` (index into :attr:`TraceSet.paths`)
and ``row`` (row inside that shard's activation files).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
import pandas as pd

from earlywarn.traces.contract import activation_nonfinite
from earlywarn.traces.shard import Shard, TraceError, layer_file, open_layer, read_shard

#: rows read per chunk when streaming activations: at most this many rows, and at most
#: CHUNK_BYTES of float32 per chunk (≈ 760 rows at d = 11008), so memory use does not grow with d
DEFAULT_CHUNK = 2048
CHUNK_BYTES = 32 << 20


def chunk_rows(d: int, chunk: int | None = None) -> int:
    """Rows per streamed chunk for width ``d`` (``chunk`` caps it further)."""
    rows = max(64, CHUNK_BYTES // max(4 * int(d), 1))
    return int(min(rows, chunk if chunk else DEFAULT_CHUNK))


def envs(manifest) -> int:
    """The environments decoded together per step when the shard was collected (its manifest's
    ``envs``, ``rollout.envs``; 1 for shards from before it was recorded, all serial)."""
    return int(manifest.get("envs") or 1)


class TraceSet:
    """Shards of one policy/site (and one kind: rollout or imported) read together; every shard is
    checked against the trace contract as it is read (:func:`~earlywarn.traces.shard.read_shard`);
    shards of different ``rollout.envs`` (:func:`envs`) are refused with a one-line
    :class:`TraceError` naming both.

    Parameters
    ----------
    paths : shard directories (each with ``manifest.json``).
    verify : check the sha256 of ``episodes.parquet`` and ``steps.parquet`` (activation files
        are checked lazily by :meth:`verify_layer`, they are large).

    Attributes
    ----------
    episodes : DataFrame, one row per episode, plus ``shard`` (int) and ``shard_path`` (str).
    steps : DataFrame, one row per step, plus ``shard`` (int) and ``grow`` (int64 global row).
    offsets : int64 array (n_shards + 1,), global row offset of each shard.
    """

    def __init__(self, paths: Sequence[str | Path], verify: bool = True):
        if not paths:
            raise TraceError("trace: no shards given")
        self.paths = [Path(p) for p in paths]
        shards = [read_shard(p, verify=["episodes.parquet", "steps.parquet"] if verify else False)
                  for p in self.paths]
        self.manifests = [s.manifest for s in shards]
        first = shards[0]
        for s in shards[1:]:                # every shard like the first, or a line naming the odd one
            for what, a, b in (("trace_kind", s.kind, first.kind), ("layers", s.layers, first.layers), ("d", s.d, first.d),
                               ("site", s.site, first.site), ("policy", s.policy, first.policy)):
                if a != b:
                    raise TraceError(f"trace: {s.path} records {what} {a}, but {first.path} records {b}")
            n, n0 = envs(s.manifest), envs(first.manifest)
            if n != n0:
                raise TraceError(f"trace: {s.path} was collected with rollout.envs = {n}, but {first.path} with "
                                 f"{n0} (batched decoding is a different run; shards of different N are not mixed)")
        self.kind: str = first.kind
        self.layers: list[int] = list(first.layers)
        self.d: int = first.d
        self.site: str = first.site
        self.policy: str = first.policy
        n_rows = [len(s.steps) for s in shards]
        self.offsets = np.concatenate([[0], np.cumsum(n_rows)]).astype(np.int64)
        eps, steps = [], []
        for i, s in enumerate(shards):
            e = s.episodes.copy()
            e["shard"] = i
            e["shard_path"] = str(self.paths[i])
            eps.append(e)
            st = s.steps.copy()
            st["shard"] = i
            st["grow"] = st["row"].to_numpy(np.int64) + self.offsets[i]
            steps.append(st)
        self.episodes = pd.concat(eps, ignore_index=True)
        self.steps = pd.concat(steps, ignore_index=True)
        dup = self.episodes["episode_id"].duplicated(keep=False)
        if dup.any():
            eid = self.episodes["episode_id"][dup].iloc[0]
            where = sorted(self.episodes.loc[self.episodes["episode_id"] == eid, "shard_path"])
            raise TraceError(f"trace: episode id {eid!r} appears in more than one shard: {', '.join(where)}")

    @property
    def n_rows(self) -> int:
        return int(self.offsets[-1])

    @property
    def has_disagreement(self) -> bool:
        return "disagreement" in self.steps.columns and self.steps["disagreement"].notna().any()

    def world(self, shard: int) -> pd.DataFrame:
        """Shard ``shard``'s world.parquet (checksum-verified and checked against the contract; one
        row per shard row), the world state its detectors read (:mod:`earlywarn.analysis.detectors`).
        An imported shard has none: a one-line TraceError."""
        lo, hi = int(self.offsets[shard]), int(self.offsets[shard + 1])
        steps = self.steps.iloc[lo:hi]
        eps = self.episodes[self.episodes["shard"] == shard]
        return Shard(self.paths[shard], self.manifests[shard], eps, steps).world()

    def _check_layer(self, layer: int) -> None:
        if int(layer) not in self.layers:
            raise TraceError(f"trace: shards hold layers {self.layers}, not {layer}")

    def verify_layer(self, layer: int) -> None:
        """Check every shard's activation file of ``layer`` against its manifest checksum."""
        self._check_layer(layer)
        for p in self.paths:
            read_shard(p, verify=[layer_file(layer)])

    def _open(self, shard: int, layer: int) -> np.ndarray:
        return open_layer(self.paths[shard] / layer_file(layer), self.offsets[shard + 1] - self.offsets[shard], self.d)

    def _refuse_nonfinite(self, shard: int, layer: int, local: np.ndarray, block: np.ndarray) -> None:
        """A one-line TraceError naming the file, layer, row and episode of the first row of
        ``block`` (rows ``local`` of ``shard``) that holds NaN or ±inf."""
        fin = np.isfinite(block)
        bad = int(np.flatnonzero(~fin.all(axis=1))[0])
        row = int(local[bad])
        st = self.steps.iloc[int(self.offsets[shard]) + row]
        raise TraceError(activation_nonfinite(self.paths[shard], layer, row, int(np.flatnonzero(~fin[bad])[0]),
                                              st["episode_id"], st["t"]))

    def gather(self, layer: int, grows: np.ndarray, dtype=np.float32,
               chunk: int = DEFAULT_CHUNK) -> np.ndarray:
        """Activations of ``layer`` at global rows ``grows`` → array (len(grows), d).

        Reads through short-lived memory maps in sorted order (one map per shard and chunk, so
        resident pages are released after each chunk). Output order follows ``grows``.
        """
        self._check_layer(layer)
        grows = np.asarray(grows, dtype=np.int64)
        out = np.empty((len(grows), self.d), dtype=dtype)
        for idx, block in self.iter_blocks(layer, grows, chunk=chunk, dtype=dtype):
            out[idx] = block
        return out

    def iter_blocks(self, layer: int, grows: np.ndarray, chunk: int | None = None,
                    dtype=np.float32) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield ``(positions, block)``: ``block`` (len(positions), d) holds the activations of
        ``grows[positions]``. At most :func:`chunk_rows` rows are in memory at a time."""
        self._check_layer(layer)
        chunk = chunk_rows(self.d, chunk)
        grows = np.asarray(grows, dtype=np.int64)
        order = np.argsort(grows, kind="stable")
        sorted_rows = grows[order]
        shard_of = np.searchsorted(self.offsets, sorted_rows, side="right") - 1
        if len(grows) and (sorted_rows[0] < 0 or sorted_rows[-1] >= self.n_rows):
            raise TraceError("trace: global row out of range")
        start = 0
        while start < len(order):
            s = shard_of[start]
            stop = min(start + chunk, int(np.searchsorted(shard_of, s, side="right")))
            local = sorted_rows[start:stop] - self.offsets[s]
            mm = self._open(int(s), layer)
            if local[-1] - local[0] + 1 == len(local):      # contiguous run: slice
                block = np.asarray(mm[local[0]:local[-1] + 1], dtype=dtype)
            else:
                block = np.asarray(mm[local], dtype=dtype)
            del mm
            if not np.isfinite(block).all():
                self._refuse_nonfinite(int(s), layer, local, block)
            yield order[start:stop], block
            start = stop

    def rows(self, layer: int, grows: np.ndarray) -> "LayerRows":
        """The activations of ``layer`` at global rows ``grows`` as a lazy (len(grows), d)
        array-like (:class:`LayerRows`): monitors stream it in chunks, ``np.asarray`` gathers it."""
        self._check_layer(layer)
        return LayerRows(self, int(layer), np.asarray(grows, dtype=np.int64))


def manifest_layers(paths: Iterable[str | Path]) -> tuple[list[int] | None, str]:
    """Layers recorded by every shard among ``paths`` that already exists (reads only manifests).

    Returns ``(layers, source)``; ``layers`` is None when no shard exists yet. ``source`` names
    where they come from for an error message: the first shard when all agree, else the first
    shard whose layers differ from the first's (the odd one) beside the first. Used at parse
    time to check ``capture.layers``/``paper.layers`` against the traces.
    """
    import json

    found, first, odd = None, None, None
    for p in paths:
        m = Path(p) / "manifest.json"
        if m.is_file():
            with open(m) as fh:
                layers = sorted(int(x) for x in json.load(fh).get("layers", []))
            if found is None:
                found, first = layers, (p, layers)
            else:
                if odd is None and layers != first[1]:
                    odd = (p, layers)
                found = sorted(set(found) & set(layers))
    if found is None:
        return None, ""
    if odd is None:
        return found, f"the traces ({first[0]})"
    return found, (f"the traces (shard {odd[0]} records layers {odd[1]}, unlike {first[0]}, which records "
                   f"{first[1]})")


class LayerRows:
    """Rows of one layer of a :class:`TraceSet`, read on demand (an array-like for monitors).

    ``shape`` is (n, d); ``iter_blocks()`` yields ``(positions, block)`` pairs in storage order
    (at most :func:`chunk_rows` rows each); ``np.asarray(rows)`` gathers all rows as float32.
    ``site``, ``layer``, ``d`` and ``policy`` say where the rows come from, so a monitor can
    refuse rows of another site, layer or width.
    """

    def __init__(self, traces: TraceSet, layer: int, grows: np.ndarray):
        self.traces, self.layer, self.grows = traces, int(layer), grows
        self.site, self.d, self.policy = traces.site, traces.d, traces.policy
        self.shape = (len(grows), traces.d)
        self.ndim = 2

    def __len__(self) -> int:
        return self.shape[0]

    def iter_blocks(self, chunk: int | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        return self.traces.iter_blocks(self.layer, self.grows, chunk=chunk)

    def __array__(self, dtype=None, copy=None):
        return self.traces.gather(self.layer, self.grows, dtype=dtype or np.float32)
