"""Activation monitors: one estimator interface, one registry.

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
  positives, far negatives, band omitted); ``y`` = the step label, ``groups`` unused.

A new monitor is one class decorated with :func:`register_monitor`: the fit stage fits it at
every layer, the score, metrics, bootstrap and warning stages give it a column, and the paper
tables and the layer figure show it (its :attr:`~Monitor.name`, :attr:`~Monitor.short`,
:attr:`~Monitor.marker` and :attr:`~Monitor.color`). Monitors carry the metadata of what they
were fitted on (:class:`MonitorMeta`).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Mapping, Sequence

import numpy as np
from scipy.special import expit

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

    def score(self, X) -> np.ndarray:
        """Scores (n,) of rows ``X`` (n, d); NaN everywhere if the monitor is undefined."""
        self._check_X(X)
        out = np.full(X.shape[0], np.nan)
        if not self.defined_:
            return out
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


def register_monitor(cls: type[Monitor]) -> type[Monitor]:
    """Class decorator: add a :class:`Monitor` subclass to :data:`MONITORS` under its ``kind``."""
    if not cls.kind or cls.kind in ("monitor", "disagreement") or "_" in cls.kind:
        raise ValueError(f"monitor: kind {cls.kind!r} is not allowed (a new word without '_')")
    if cls.fit_rows not in ("episodes", "labelled"):
        raise ValueError(f"monitor: {cls.kind}.fit_rows = {cls.fit_rows!r} (allowed: episodes, labelled)")
    MONITORS[cls.kind] = cls
    return cls


@register_monitor
class MeanDirection(Monitor):
    """Unit vector between failed and successful episode means; score = signed projection.

    Each episode is first averaged over its (non-post-failure) steps, so long episodes do not
    weigh more; ``direction_ = (mean_fail − mean_succ) / ||·||``.
    """

    kind = "direction"
    name = "Mean direction"
    short = "Direction"
    title = "Direction-monitor"
    marker = "o"
    color = "#1b6ca8"
    fit_rows = "episodes"
    warning_table = True

    def fit(self, X, y, groups=None) -> "MeanDirection":
        """``X`` (n, d); ``y`` (n,) 1 iff the row's episode failed; ``groups`` (n,) episode
        ids. Rows are read in chunks (per-episode float64 sums, never a float64 copy of X)."""
        if groups is None:
            raise MonitorError("monitor: direction needs groups (the episode id of every row)")
        failed = np.asarray(y).astype(bool)
        codes, uniq = _codes(groups)
        sums = None
        self.meta.d = int(X.shape[1])
        for pos, block in _blocks(X):
            if sums is None:
                sums = np.zeros((len(uniq), block.shape[1]))
            c = codes[pos]
            if np.any(c[1:] < c[:-1]):
                o = np.argsort(c, kind="stable")
                c, block = c[o], block[o]
            starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
            ends = np.r_[starts[1:], len(c)]
            for a, b in zip(starts, ends):
                sums[c[a]] += block[a:b].sum(0, dtype=np.float64)
        counts = np.bincount(codes, minlength=len(uniq))
        ep_failed = np.zeros(len(uniq), bool)
        ep_failed[codes] = failed
        if sums is None:
            self.defined_, self.reason_ = False, "no fitting rows"
            self.direction_ = np.full(self.meta.d, np.nan)
            return self
        means = sums / np.maximum(counts, 1)[:, None]
        nf, ns = int(ep_failed.sum()), int((~ep_failed).sum())
        self.meta.n_pos, self.meta.n_neg, self.meta.n_fit_rows = nf, ns, int(counts.sum())
        if nf == 0 or ns == 0:
            self.defined_ = False
            self.reason_ = f"needs failed and successful episodes (got {nf} failed, {ns} successful)"
            self.direction_ = np.full(means.shape[1], np.nan)
            return self
        diff = means[ep_failed].mean(0) - means[~ep_failed].mean(0)
        norm = float(np.linalg.norm(diff))
        if not norm > 0:
            self.defined_, self.reason_ = False, "failed and successful means coincide"
            self.direction_ = np.full(means.shape[1], np.nan)
            return self
        self.direction_ = diff / norm
        self.defined_, self.reason_ = True, ""
        return self

    def _score_block(self, block):
        return _matvec(block, self.direction_)

    def _arrays(self):
        return {"direction": np.asarray(self.direction_, np.float64)}

    def _set_arrays(self, arrays):
        self.direction_ = arrays["direction"]


@register_monitor
class LogisticProbe(Monitor):
    """Standardise on the fitting subset, L2 logistic regression (C, balanced classes, lbfgs);
    score = sigmoid. Fitted on the capped fitting subset only."""

    kind = "logistic"
    name = "Logistic probe"
    short = "Logistic"
    title = "Logistic-probe"
    marker = "s"
    color = "#d1495b"
    fit_rows = "labelled"
    config_keys = ("fit.logistic_c", "fit.max_iter")
    warning_table = True

    def __init__(self, meta: MonitorMeta | None = None, C: float = 1.0, max_iter: int = 1000):
        super().__init__(meta)
        self.C, self.max_iter = float(C), int(max_iter)

    @classmethod
    def from_config(cls, meta, cfg):
        return cls(meta, C=cfg["fit"]["logistic_c"], max_iter=cfg["fit"]["max_iter"])

    def get_params(self):
        return {"C": self.C, "max_iter": self.max_iter}

    def fit(self, X, y, groups=None) -> "LogisticProbe":
        """``X`` (n, d) fitting rows (an array is copied; trace rows are gathered once, as
        float32, and standardised in place), ``y`` (n,) in {0, 1}; ``groups`` unused."""
        from sklearn.linear_model import LogisticRegression

        y = np.asarray(y).astype(int)
        self.meta.d = int(X.shape[1])
        self.meta.n_fit_rows, self.meta.n_pos = int(len(y)), int(y.sum())
        self.meta.n_neg = int(len(y) - y.sum())
        if self.meta.n_pos == 0 or self.meta.n_neg == 0:
            self.defined_ = False
            self.reason_ = f"needs both classes (got {self.meta.n_pos} positive, {self.meta.n_neg} negative rows)"
            self.mean_ = self.scale_ = self.coef_ = np.full(self.meta.d, np.nan)
            self.intercept_ = np.nan
            return self
        X = np.asarray(X, dtype=np.float32) if hasattr(X, "iter_blocks") else np.array(X, dtype=np.float32)
        # two-pass mean/variance in float64 over row chunks: temporaries are SUB x d, never n x d
        mean = np.zeros(X.shape[1])
        for i in range(0, X.shape[0], SUB):
            mean += X[i:i + SUB].sum(0, dtype=np.float64)
        mean /= X.shape[0]
        var = np.zeros(X.shape[1])
        for i in range(0, X.shape[0], SUB):
            var += ((X[i:i + SUB] - mean) ** 2).sum(0)
        scale = np.sqrt(var / X.shape[0])
        scale[scale == 0] = 1.0
        m32, s32 = mean.astype(np.float32), scale.astype(np.float32)
        for i in range(0, X.shape[0], SUB):         # standardise in place (float32)
            X[i:i + SUB] -= m32
            X[i:i + SUB] /= s32
        clf = LogisticRegression(C=self.C, class_weight="balanced", max_iter=self.max_iter,
                                 solver="lbfgs")
        clf.fit(X, y)
        self.mean_, self.scale_ = mean, scale
        self.coef_ = clf.coef_.ravel().astype(np.float64)
        self.intercept_ = float(clf.intercept_[0])
        self.n_iter_ = int(np.max(clf.n_iter_))
        self.defined_, self.reason_ = True, ""
        return self

    def decision_function(self, X) -> np.ndarray:
        """``w·(x − mean)/scale + b`` of raw rows ``X`` (n, d), float64, in row sub-blocks."""
        w = self.coef_ / self.scale_
        b = self.intercept_ - float(self.mean_ @ w)
        return _matvec(X, w) + b

    def _score_block(self, block):
        return expit(self.decision_function(block))

    def _arrays(self):
        return {"mean": self.mean_, "scale": self.scale_, "coef": self.coef_,
                "intercept": np.array([self.intercept_])}

    def _set_arrays(self, arrays):
        self.mean_, self.scale_, self.coef_ = arrays["mean"], arrays["scale"], arrays["coef"]
        self.intercept_ = float(arrays["intercept"][0])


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
