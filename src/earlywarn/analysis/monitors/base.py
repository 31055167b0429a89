"""Monitors: one estimator interface, one registry (the package :mod:`earlywarn.analysis.monitors`).

Every monitor is a small scikit-learn-style estimator over one layer's activations::

    m = MONITORS["logistic"].from_config(meta, cfg)   # or LogisticProbe(meta, C=1.0)
    m.fit(X, y, groups)                              # -> m
    s = m.score(X)                                   # (n,) float64

``X`` is (n, d): an array (float16/32/64, or a memory map) or the lazy rows of a trace
(:meth:`earlywarn.traces.traceset.TraceSet.rows`), which are streamed in chunks and checked
against the monitor's site, layer and width. ``y`` (n,) and ``groups`` (n,) depend on the
monitor's :attr:`Monitor.fit_rows`:

* ``"episodes"``: every kept step of the fitting episodes; ``y`` = 1 iff the step's episode
  failed, ``groups`` = episode ids (the mean direction averages each episode first);
* ``"labelled"``: the capped label subset (:func:`earlywarn.analysis.labels.fit_subset`:
  positives, far negatives, band omitted); ``y`` = the step label, ``groups`` unused;
* ``"trajectories"``: every step of the fitting episodes, the post-failure steps included, in
  time order within each episode; ``y`` = 1 iff the episode failed, ``groups`` = episode ids.
  Nothing of τ reaches such a monitor (``"episodes"`` rows end at τ in failed episodes);
* ``"steps"``: every kept step of the fitting episodes (no cap, the band included); ``y`` = the
  step label, ``groups`` = episode ids (a prior over time fitted on the label itself).

What a monitor reads is its :attr:`~Monitor.source`: ``"layer"`` (one layer's activations, the
default) or something the trace records without the policy's internals (``"state"``: the steps
table, the robot state, the time, the action output; ``"image"``: the input frames;
:mod:`earlywarn.analysis.observations`); a monitor of another source is fitted once per fold (not
per layer) on the rows its :meth:`~Monitor.features` returns and has one score column named by
its kind; :meth:`~Monitor.available` says whether the traces record that source at all (a
monitor whose source is absent is left out). A layer monitor with ``sweep = False`` is fitted only at the layers ``baselines.layers``
names (:func:`baseline_layers`), and ``running = "max"`` makes its score column the
max-so-far of its per-step scores within each episode. :attr:`~Monitor.role` says what it is in
the tables: ``"activations"`` (a monitor of the policy's internals), ``"learned"`` (a learned
baseline on one layer), ``"observation"`` (no activations), ``"clock"`` (time and task alone) or
``"diagnostic"`` (what a protocol leaks, e.g. the episode's full length: never a baseline).

A new monitor is one file in this package with one class decorated with
:func:`register_monitor`, and its import in the package's ``__init__`` (the registry entry):
the fit stage fits it, the score, metrics, bootstrap and warning stages give it a column, and
the paper tables and figures show it (its :attr:`~Monitor.name`, :attr:`~Monitor.short`,
:attr:`~Monitor.marker` and :attr:`~Monitor.color`). Monitors carry the metadata of what they
were fitted on (:class:`MonitorMeta`).
"""
from __future__ import annotations

import contextlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Mapping, Sequence

import numpy as np

CHUNK = 4096
#: rows per float64 sub-block in scoring / variance (bounds temporaries to ~SUB x d x 8 bytes)
SUB = 512


def _matvec(block: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``block @ w`` in float64 without a float64 copy of the whole block: (n, d) @ (d,) → (n,)."""
    out = np.empty(block.shape[0])
    for i in range(0, block.shape[0], SUB):
        out[i:i + SUB] = np.asarray(block[i:i + SUB], dtype=np.float64) @ w
    return out


def _blocks(X, chunk: int = CHUNK) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(positions, float32 block)`` pairs covering the rows of ``X`` (array or trace rows)."""
    if hasattr(X, "iter_blocks"):
        yield from X.iter_blocks()
        return
    for i in range(0, X.shape[0], chunk):
        yield np.arange(i, min(i + chunk, X.shape[0])), np.asarray(X[i:i + chunk], dtype=np.float32)


class MonitorError(ValueError):
    """A monitor is applied to data it was not fitted for."""


@dataclass
class MonitorMeta:
    policy: str = ""
    site: str = ""
    layer: int = -1
    d: int = 0
    K: int = 0
    protocol: str = ""
    fold: str = "all"
    fit_episodes: list = field(default_factory=list)
    n_fit_rows: int = 0
    n_pos: int = 0
    n_neg: int = 0
    #: what the fit stage measured about the fitted monitor (e.g. ``cosine_shift_offset``)
    diagnostics: dict = field(default_factory=dict)


class Monitor:
    """Base class: ``fit(X, y, groups=None)`` → self, ``score(X)`` → (n,) float64.

    Class attributes a subclass sets: ``kind`` (registry key and score-column prefix), ``name``
    (display name, e.g. "Logistic probe"), ``short`` (column-group title, e.g. "Logistic"),
    ``title`` (caption noun, e.g. "Logistic-probe warnings"),
    ``marker`` / ``color`` (layer figure), ``fit_rows`` ("episodes" or "labelled", see the
    module docstring), ``config_keys`` (the config values :meth:`from_config` reads) and
    ``warning_table`` (whether the paper has a response-policy table of its own for it).
    """

    kind = "monitor"
    name = "Monitor"
    short = "Monitor"
    title = "Monitor"
    marker = "o"
    color = "#555555"
    fit_rows = "labelled"
    config_keys: tuple = ()
    warning_table = False
    #: what it reads: "layer" (activations) or an observation source ("state", "image")
    source = "layer"
    #: fitted at every layer (True) or only at the layers of ``baselines.layers`` (False)
    sweep = True
    #: None: the score column holds the per-step scores; "max": their max-so-far per episode
    running: str | None = None
    #: what it reads, for tables ("" = the layer)
    reads = ""
    #: what it is in the tables: activations | learned | observation | clock (module docstring)
    role = "activations"

    def __init__(self, meta: MonitorMeta | None = None):
        self.meta = meta or MonitorMeta()
        self.defined_ = False
        self.reason_ = "not fitted"

    @classmethod
    def from_config(cls, meta: MonitorMeta, cfg: Mapping) -> "Monitor":
        """A monitor with the parameters the (validated) config sets for it."""
        return cls(meta)

    # -- compatibility -------------------------------------------------------------------
    def check_compatible(self, site: str, layer: int, d: int, policy: str | None = None) -> None:
        """Raise :class:`MonitorError` unless (site, layer, d[, policy]) are those the monitor
        was fitted on."""
        m = self.meta
        if (str(site), int(layer), int(d)) != (m.site, int(m.layer), int(m.d)) or (
                policy is not None and m.policy and str(policy) != m.policy):
            raise MonitorError(
                f"monitor: {self.kind} was fitted on policy {m.policy!r} site {m.site!r} layer {m.layer} "
                f"d={m.d}; the trace is policy {policy!r} site {site!r} layer {layer} d={d}")

    def _check_X(self, X) -> None:
        if hasattr(X, "iter_blocks"):           # trace rows know where they come from
            self.check_compatible(X.site, X.layer, X.d, X.policy)
        if X.ndim != 2 or X.shape[1] != self.meta.d:
            raise MonitorError(f"monitor: {self.kind} expects (n, {self.meta.d}) rows, got {X.shape}")

    # -- the estimator interface ---------------------------------------------------------
    def fit(self, X, y, groups=None) -> "Monitor":  # pragma: no cover - abstract
        raise NotImplementedError

    def _score_block(self, block: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    @classmethod
    def available(cls, traces) -> bool:
        """Whether ``traces`` record what this monitor reads at all (default: yes). The fit stage
        leaves out a monitor that is not available (no row in any table: e.g. the robot-state
        probe on imported traces, which have no robot state); one that is available but lacks
        some rows is fitted undefined, its scores NaN."""
        return True

    def features(self, traces, grows: np.ndarray) -> np.ndarray:
        """The (n, d) rows an observation monitor (``source != "layer"``) reads at global rows
        ``grows`` of ``traces`` (raises
        :class:`~earlywarn.analysis.observations.FeaturesUnavailable` when the traces lack them)."""
        raise MonitorError(f"monitor: {self.kind} reads layer activations, not observation features")

    def score(self, X) -> np.ndarray:
        """Scores (n,) of rows ``X`` (n, d); NaN everywhere if the monitor is undefined (not
        fitted, or fitted without the rows it needs). Trace rows of another site, layer or
        policy are refused either way."""
        out = np.full(X.shape[0], np.nan)
        if not self.defined_:
            if hasattr(X, "iter_blocks"):
                self.check_compatible(X.site, X.layer, X.d, X.policy)
            return out
        self._check_X(X)
        for pos, block in _blocks(X):
            out[pos] = self._score_block(block)
        return out

    # -- persistence ---------------------------------------------------------------------
    def _arrays(self) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    def _set_arrays(self, arrays: dict) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def to_record(self) -> tuple[dict, dict]:
        head = {"kind": self.kind, "meta": asdict(self.meta), "defined": self.defined_,
                "reason": self.reason_, "params": self.get_params()}
        return head, self._arrays()

    def get_params(self) -> dict:
        return {}


#: every registered monitor class by kind, in registration order (the order of tables/figures)
MONITORS: dict[str, type[Monitor]] = {}
#: the rows a monitor may be fitted on (module docstring) and the feature sources it may read
FIT_ROWS = ("episodes", "labelled", "trajectories", "steps")
SOURCES = ("layer", "state", "image")
ROLES = ("activations", "learned", "observation", "clock", "diagnostic")


def sweep_kinds(kinds=None) -> list[str]:
    """The registered kinds (of ``kinds``, default all) fitted at every layer: the monitors of
    the layer tables and the layer figure."""
    return [k for k in (MONITORS if kinds is None else kinds)
            if k in MONITORS and MONITORS[k].source == "layer" and MONITORS[k].sweep]


def baseline_layers(cfg: Mapping, layers: Sequence[int]) -> list[int]:
    """The layers of ``layers`` that ``baselines.layers`` names: ``deepest`` (the default: the
    last of them), ``all``, or a list (each must be among ``layers``)."""
    layers = sorted(int(l) for l in layers)
    want = (cfg.get("baselines") or {}).get("layers", "deepest")
    if not layers:
        return []
    if want == "deepest":
        return [layers[-1]]
    if want == "all":
        return layers
    bad = [int(l) for l in want if int(l) not in layers]
    if bad:
        from earlywarn.config import ConfigError

        raise ConfigError(f"config: baselines.layers has {bad[0]}, which is not an analysed layer "
                          f"(allowed values: deepest, all, or a list of {', '.join(map(str, layers))})")
    return sorted(int(l) for l in want)


def register_monitor(cls: type[Monitor]) -> type[Monitor]:
    """Class decorator: add a :class:`Monitor` subclass to :data:`MONITORS` under its ``kind``."""
    if not cls.kind or cls.kind in ("monitor", "disagreement") or "_" in cls.kind:
        raise ValueError(f"monitor: kind {cls.kind!r} is not allowed (a new word without '_')")
    if cls.fit_rows not in FIT_ROWS:
        raise ValueError(f"monitor: {cls.kind}.fit_rows = {cls.fit_rows!r} (allowed: {', '.join(FIT_ROWS)})")
    if cls.source not in SOURCES:
        raise ValueError(f"monitor: {cls.kind}.source = {cls.source!r} (allowed: {', '.join(SOURCES)})")
    if cls.role not in ROLES:
        raise ValueError(f"monitor: {cls.kind}.role = {cls.role!r} (allowed: {', '.join(ROLES)})")
    MONITORS[cls.kind] = cls
    return cls


def _codes(groups) -> tuple[np.ndarray, np.ndarray]:
    uniq, codes = np.unique(np.asarray(groups), return_inverse=True)
    return codes.astype(np.int64), uniq


def save_monitors(path: str | Path, monitors: Sequence[Monitor]) -> None:
    """Several monitors in one ``.npz`` (a JSON header + float64 arrays per monitor)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    heads, arrays = [], {}
    for i, m in enumerate(monitors):
        head, arr = m.to_record()
        heads.append(head)
        for k, v in arr.items():
            arrays[f"m{i}_{k}"] = np.asarray(v, dtype=np.float64)
    arrays["header"] = np.array(json.dumps(heads, sort_keys=True))
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def load_monitors(path: str | Path) -> list[Monitor]:
    """The monitors :func:`save_monitors` wrote, in order (each kind must be registered)."""
    with np.load(path, allow_pickle=False) as z:
        heads = json.loads(str(z["header"]))
        out = []
        for i, head in enumerate(heads):
            cls = MONITORS[head["kind"]]
            m = cls(MonitorMeta(**head["meta"]), **head.get("params", {}))
            m.defined_, m.reason_ = bool(head["defined"]), head["reason"]
            prefix = f"m{i}_"
            m._set_arrays({k[len(prefix):]: z[k] for k in z.files if k.startswith(prefix)})
            out.append(m)
    return out


def find(monitors: Iterable[Monitor], kind: str, layer: int, fold: str = "all") -> Monitor:
    for m in monitors:
        if m.kind == kind and int(m.meta.layer) == int(layer) and m.meta.fold == fold:
            return m
    raise MonitorError(f"monitor: no {kind} monitor for layer {layer}, fold {fold}")


# ---------------------------------------------------------------------------------------------
# shared by the monitors trained from episode outcomes (safemlp, taufree)
# ---------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _one_thread():
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield torch
    finally:
        torch.set_num_threads(old)


def _standardise(X) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows as float64 standardised, mean (d,), scale (d,)) of ``X`` (n, d) (an array or trace rows)."""
    X = np.asarray(X, dtype=np.float64)
    mean = X.mean(0)
    scale = X.std(0)
    scale[scale == 0] = 1.0
    return (X - mean) / scale, mean, scale


def _episodes(groups, n: int) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """(codes (n,), unique ids, [row positions of each episode, in the given (time) order])."""
    if groups is None:
        raise MonitorError("monitor: needs groups (the episode id of every row)")
    codes, uniq = _codes(groups)
    if len(codes) != n:
        raise MonitorError(f"monitor: {len(codes)} groups for {n} rows")
    order = np.argsort(codes, kind="stable")          # keeps each episode's rows in their order
    bounds = np.flatnonzero(np.r_[True, codes[order][1:] != codes[order][:-1], True])
    return codes, uniq, [order[a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def _padded(eps: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(index (E, T_max), mask (E, T_max)): row positions of each episode, padded with its
    last row (so a running max over the padding changes nothing)."""
    T = max(len(e) for e in eps)
    idx = np.empty((len(eps), T), np.int64)
    mask = np.zeros((len(eps), T), bool)
    for i, e in enumerate(eps):
        idx[i, :len(e)] = e
        idx[i, len(e):] = e[-1]
        mask[i, :len(e)] = True
    return idx, mask


def _outcomes(y, codes: np.ndarray, n_eps: int) -> np.ndarray:
    """Episode failed (E,) from row labels ``y`` (n,) = 1 iff the row's episode failed."""
    failed = np.zeros(n_eps, bool)
    failed[codes] = np.asarray(y).astype(bool)
    return failed


def _outcome_rows(mon, X, y, groups):
    """The shared start of an outcome-trained monitor's ``fit``: records the fitting counts in
    ``mon.meta``, standardises ``X`` (setting ``mon.mean_``, ``mon.scale_``) and returns
    ``(Z, failed, eps, idx, mask, nf, ns)``, or a string saying why the monitor is undefined (no
    rows, or not both failed and successful episodes)."""
    mon.meta.d = int(X.shape[1])
    n = int(X.shape[0])
    if n == 0:
        return "no fitting rows"
    codes, uniq, eps = _episodes(groups, n)
    failed = _outcomes(y, codes, len(uniq))
    nf, ns = int(failed.sum()), int((~failed).sum())
    mon.meta.n_pos, mon.meta.n_neg, mon.meta.n_fit_rows = nf, ns, n
    if nf == 0 or ns == 0:
        return f"needs failed and successful episodes (got {nf} failed, {ns} successful)"
    Z, mon.mean_, mon.scale_ = _standardise(X)
    idx, mask = _padded(eps)
    return Z, failed, eps, idx, mask, nf, ns


#: supervision each ``fit_rows`` implies (tables)
SUPERVISION = {"labelled": "$\\tau$ window", "episodes": "outcome (to $\\tau$)", "trajectories": "outcome only",
               "steps": "$\\tau$ window (prior)"}


def supervision(cls: type[Monitor]) -> str:
    """What a monitor class learns from, in words (for tables)."""
    return SUPERVISION.get(cls.fit_rows, cls.fit_rows)

