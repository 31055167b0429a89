"""The baselines beside the activation probes, each a registered monitor.

* :class:`StateProbe` (``obsstate``) and :class:`ImageProbe` (``obsimage``): *observation-only*
  probes: the logistic probe's recipe (standardise on the fitting subset, L2 logistic regression
  with ``fit.logistic_c``, balanced classes, lbfgs; fitted on the capped label subset) on
  features that do not come from the policy (:mod:`earlywarn.analysis.observations`): the robot
  state plus the time index, or the policy's (shifted) input image downsampled plus its mean,
  variance and dark-pixel fraction. Fitted once per fold, one score column each.
* :class:`SafeMLP` (``safemlp``): a learned monitor *in the style of* SAFE (Gu et al. 2025,
  SAFE-MLP): a one-hidden-layer MLP on one layer's activations, trained from episode outcomes
  with a cumulative-score objective and scored max-so-far. Not a reimplementation: the loss
  below is our reading of that recipe.
* :class:`TauFree` (``taufree``): a monitor that needs no failure time, *in the style of*
  Hide-and-Seek (Park et al. 2026): a linear projection of one layer trained from trajectory-level
  success/failure only, with an inter-trajectory and an intra-trajectory ranking objective. If it
  matches the τ-labelled probes held out, the study's dependence on heuristic failure times is
  itself measured. Again not a reimplementation.

The learned monitors are fitted only at the layers ``baselines.layers`` names (``sweep =
False``), deterministically (a fixed seed, one thread, float64 full-batch Adam in torch, which is
imported only when they are fitted).
"""
from __future__ import annotations

import contextlib

import numpy as np

from earlywarn.analysis.monitors import (SUB, LogisticProbe, Monitor, MonitorError, MonitorMeta, _codes,
                                         register_monitor)
from earlywarn.analysis.observations import image_features, state_features


# ---------------------------------------------------------------------------------------------
# observation-only probes
# ---------------------------------------------------------------------------------------------
@register_monitor
class StateProbe(LogisticProbe):
    """The logistic probe on the robot state + time index (``state_features``: (n, 10):
    end-effector position and quaternion, two finger joints, ``t / max_steps``)."""

    kind = "obsstate"
    name = "Robot state + time (logistic)"
    short = "State"
    title = "State-probe"
    marker = "v"
    color = "#8d6a9f"
    fit_rows = "labelled"
    source = "state"
    sweep = False
    reads = "robot state, $t$"
    warning_table = False
    config_keys = ("fit.logistic_c", "fit.max_iter", "env.max_steps")

    def __init__(self, meta: MonitorMeta | None = None, C: float = 1.0, max_iter: int = 1000,
                 max_steps: int = 520):
        super().__init__(meta, C, max_iter)
        self.max_steps = int(max_steps)

    @classmethod
    def from_config(cls, meta, cfg):
        return cls(meta, C=cfg["fit"]["logistic_c"], max_iter=cfg["fit"]["max_iter"],
                   max_steps=cfg["env"]["max_steps"])

    def get_params(self):
        return {**super().get_params(), "max_steps": self.max_steps}

    def features(self, traces, grows):
        return state_features(traces, grows, self.max_steps)


@register_monitor
class ImageProbe(LogisticProbe):
    """The logistic probe on the policy's input image (``image_features``: (n, 3·size² + 3):
    the size × size × 3 downsample, grey mean, grey variance, dark-pixel fraction)."""

    kind = "obsimage"
    name = "Input image (logistic)"
    short = "Image"
    title = "Image-probe"
    marker = "D"
    color = "#e09f3e"
    fit_rows = "labelled"
    source = "image"
    sweep = False
    reads = "input image"
    warning_table = False
    config_keys = ("fit.logistic_c", "fit.max_iter", "baselines.image.size", "baselines.image.dark")

    def __init__(self, meta: MonitorMeta | None = None, C: float = 1.0, max_iter: int = 1000,
                 size: int = 8, dark: float = 0.1):
        super().__init__(meta, C, max_iter)
        self.size, self.dark = int(size), float(dark)

    @classmethod
    def from_config(cls, meta, cfg):
        im = cfg["baselines"]["image"]
        return cls(meta, C=cfg["fit"]["logistic_c"], max_iter=cfg["fit"]["max_iter"], size=im["size"],
                   dark=im["dark"])

    def get_params(self):
        return {**super().get_params(), "size": self.size, "dark": self.dark}

    def features(self, traces, grows):
        return image_features(traces, grows, self.size, self.dark)


# ---------------------------------------------------------------------------------------------
# learned monitors on one layer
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


@register_monitor
class SafeMLP(Monitor):
    """A small MLP on one layer's features with a cumulative-score objective (SAFE-style).

    Model: rows standardised on the fitting rows, ``z_t = w2 · relu(W1 x_t + b1) + b2`` (hidden
    width ``hidden``). Running score: the max-so-far ``S_t = max_{u ≤ t} z_u`` within an episode.
    Loss (full batch, Adam, ``epochs`` steps at rate ``lr``): for each fitting episode the
    soft hinge ``softplus(margin − σ_e S_T)`` on its final running score ``S_T`` (the max over
    the episode), σ_e = +1 for a failed episode and −1 for a successful one: a failed episode's
    score is pushed above ``margin`` at some step, a successful one's below ``−margin``
    throughout; episodes weighted so the two outcomes weigh the same, plus
    ``weight_decay · (‖W1‖² + ‖w2‖²)``. (On synthetic traces a hinge on every ``S_t``, early
    steps included, asked failed episodes to look failed from their first step and overfitted,
    and a hard hinge stopped learning once the margin was met; the soft hinge on ``S_T`` was
    steadier across seeds, though a small MLP on few episodes still varies with its seed.)

    ``fit_rows = "episodes"``: the kept steps of the fitting episodes (up to τ in failed ones),
    ``y`` = episode failed, ``groups`` = episode ids, rows of an episode in time order. The
    per-row score is ``z_t``; the score stage turns it into the max-so-far when ``running`` is
    ``"max"`` (config ``baselines.mlp.running``). Step-level AUROC of a max-so-far score favours
    late steps (it can only rise within an episode); SAFE itself reports episode-level ROC-AUC.
    """

    kind = "safemlp"
    name = "SAFE-style MLP"
    short = "SAFE-MLP"
    title = "SAFE-style-MLP"
    marker = "P"
    color = "#2a9d8f"
    fit_rows = "episodes"
    sweep = False
    warning_table = False
    config_keys = ("baselines.mlp",)

    def __init__(self, meta: MonitorMeta | None = None, hidden: int = 32, epochs: int = 300, lr: float = 0.01,
                 weight_decay: float = 1e-2, margin: float = 1.0, seed: int = 0, running: str | None = "max"):
        super().__init__(meta)
        self.hidden, self.epochs, self.lr = int(hidden), int(epochs), float(lr)
        self.weight_decay, self.margin, self.seed = float(weight_decay), float(margin), int(seed)
        self.running = None if running in (None, "none") else str(running)

    @classmethod
    def from_config(cls, meta, cfg):
        c = cfg["baselines"]["mlp"]
        return cls(meta, hidden=c["hidden"], epochs=c["epochs"], lr=c["lr"], weight_decay=c["weight_decay"],
                   margin=c["margin"], seed=c["seed"], running=c["running"])

    def get_params(self):
        return {"hidden": self.hidden, "epochs": self.epochs, "lr": self.lr, "weight_decay": self.weight_decay,
                "margin": self.margin, "seed": self.seed, "running": self.running or "none"}

    def _undefined(self, reason: str) -> "SafeMLP":
        d, h = self.meta.d, self.hidden
        self.defined_, self.reason_ = False, reason
        self.mean_ = self.scale_ = np.full(d, np.nan)
        self.W1_, self.b1_, self.w2_, self.b2_ = np.full((d, h), np.nan), np.full(h, np.nan), np.full(h, np.nan), np.nan
        return self

    def fit(self, X, y, groups=None) -> "SafeMLP":
        """``X`` (n, d) rows (array or trace rows), ``y`` (n,) 1 iff the row's episode failed,
        ``groups`` (n,) episode ids; the rows of each episode in time order."""
        rows = _outcome_rows(self, X, y, groups)
        if isinstance(rows, str):
            return self._undefined(rows)
        Z, failed, eps, idx, mask, nf, ns = rows
        sign = np.where(failed, 1.0, -1.0)
        w = np.where(failed, 0.5 / nf, 0.5 / ns)
        with _one_thread() as torch:
            g = torch.Generator().manual_seed(self.seed)
            d, h = Z.shape[1], self.hidden
            W1 = (torch.randn(d, h, generator=g, dtype=torch.float64) / np.sqrt(d)).requires_grad_()
            b1 = torch.zeros(h, dtype=torch.float64, requires_grad=True)
            w2 = (torch.randn(h, generator=g, dtype=torch.float64) / np.sqrt(h)).requires_grad_()
            b2 = torch.zeros(1, dtype=torch.float64, requires_grad=True)
            Zt, It = torch.from_numpy(Z), torch.from_numpy(idx)
            St, Wt = torch.from_numpy(sign), torch.from_numpy(w)
            opt = torch.optim.Adam([W1, b1, w2, b2], lr=self.lr)
            for _ in range(self.epochs):
                opt.zero_grad()
                z = torch.relu(Zt @ W1 + b1) @ w2 + b2
                final = torch.cummax(z[It], dim=1).values[:, -1]       # S_T: the padding repeats the last row
                soft = torch.nn.functional.softplus(self.margin - St * final)
                loss = (Wt * soft).sum() + self.weight_decay * ((W1 ** 2).sum() + (w2 ** 2).sum())
                loss.backward()
                opt.step()
            self.W1_, self.b1_ = W1.detach().numpy().copy(), b1.detach().numpy().copy()
            self.w2_, self.b2_ = w2.detach().numpy().copy(), float(b2.detach().numpy()[0])
            self.loss_ = float(loss.detach())
        self.defined_, self.reason_ = True, ""
        return self

    def _score_block(self, block):
        out = np.empty(block.shape[0])
        for i in range(0, block.shape[0], SUB):
            x = (np.asarray(block[i:i + SUB], dtype=np.float64) - self.mean_) / self.scale_
            out[i:i + SUB] = np.maximum(x @ self.W1_ + self.b1_, 0.0) @ self.w2_ + self.b2_
        return out

    def _arrays(self):
        return {"mean": self.mean_, "scale": self.scale_, "W1": self.W1_, "b1": self.b1_, "w2": self.w2_,
                "b2": np.array([self.b2_])}

    def _set_arrays(self, arrays):
        self.mean_, self.scale_ = arrays["mean"], arrays["scale"]
        self.W1_, self.b1_, self.w2_ = arrays["W1"], arrays["b1"], arrays["w2"]
        self.b2_ = float(arrays["b2"][0])


@register_monitor
class TauFree(Monitor):
    """A linear monitor trained from trajectory outcomes only (Hide-and-Seek-style).

    Score: ``s_t = w · (x_t − mean) / scale`` (rows standardised on the fitting rows). Trained on
    every step of the fitting episodes (``fit_rows = "trajectories"``: post-failure steps
    included, so neither τ nor a label window reaches it) with, by full-batch Adam,

    * an *inter-trajectory* objective: for every (failed, successful) pair of fitting episodes,
      ``softplus(margin − (E_f − E_s))`` with the episode score ``E = log mean_t exp(s_t)`` (a
      soft maximum over the episode);
    * an *intra-trajectory* objective: for ``pairs`` step pairs ``t1 < t2`` drawn once (seeded)
      in each failed episode, ``softplus(−(s_{t2} − s_{t1}))`` (later steps of a failed episode
      above earlier ones), weighted by ``intra``;
    * ``l2 · ‖w‖²``.
    """

    kind = "taufree"
    name = "Outcome-only contrastive"
    short = "Outcome-only"
    title = "Outcome-only-contrastive"
    marker = "X"
    color = "#6c757d"
    fit_rows = "trajectories"
    sweep = False
    warning_table = False
    config_keys = ("baselines.contrast",)

    def __init__(self, meta: MonitorMeta | None = None, epochs: int = 300, lr: float = 0.05, l2: float = 1e-2,
                 margin: float = 1.0, intra: float = 1.0, pairs: int = 64, seed: int = 0):
        super().__init__(meta)
        self.epochs, self.lr, self.l2, self.margin = int(epochs), float(lr), float(l2), float(margin)
        self.intra, self.pairs, self.seed = float(intra), int(pairs), int(seed)

    @classmethod
    def from_config(cls, meta, cfg):
        c = cfg["baselines"]["contrast"]
        return cls(meta, epochs=c["epochs"], lr=c["lr"], l2=c["l2"], margin=c["margin"], intra=c["intra"],
                   pairs=c["pairs"], seed=c["seed"])

    def get_params(self):
        return {"epochs": self.epochs, "lr": self.lr, "l2": self.l2, "margin": self.margin, "intra": self.intra,
                "pairs": self.pairs, "seed": self.seed}

    def _undefined(self, reason: str) -> "TauFree":
        self.defined_, self.reason_ = False, reason
        self.mean_ = self.scale_ = self.w_ = np.full(self.meta.d, np.nan)
        return self

    def fit(self, X, y, groups=None) -> "TauFree":
        """``X`` (n, d) rows, ``y`` (n,) 1 iff the row's episode failed, ``groups`` (n,) episode
        ids; the rows of each episode in time order."""
        rows = _outcome_rows(self, X, y, groups)
        if isinstance(rows, str):
            return self._undefined(rows)
        Z, failed, eps, idx, mask, nf, ns = rows
        rng = np.random.default_rng(self.seed)
        a, b = [], []
        for e in np.flatnonzero(failed):
            rows = eps[e]
            if len(rows) < 2:
                continue
            t1 = rng.integers(0, len(rows) - 1, self.pairs)
            t2 = t1 + 1 + (rng.random(self.pairs) * (len(rows) - 1 - t1)).astype(np.int64)
            a.append(rows[t1])
            b.append(rows[t2])
        a = np.concatenate(a) if a else np.zeros(0, np.int64)
        b = np.concatenate(b) if b else np.zeros(0, np.int64)
        with _one_thread() as torch:
            Zt, It = torch.from_numpy(Z), torch.from_numpy(idx)
            Mt = torch.from_numpy(mask)
            logT = torch.log(Mt.sum(1).to(torch.float64))
            F, S = torch.from_numpy(np.flatnonzero(failed)), torch.from_numpy(np.flatnonzero(~failed))
            At, Bt = torch.from_numpy(a), torch.from_numpy(b)
            w = torch.zeros(Z.shape[1], dtype=torch.float64, requires_grad=True)
            opt = torch.optim.Adam([w], lr=self.lr)
            sp = torch.nn.functional.softplus
            for _ in range(self.epochs):
                opt.zero_grad()
                s = Zt @ w
                P = s[It].masked_fill(~Mt, -np.inf)
                E = torch.logsumexp(P, dim=1) - logT
                inter = sp(self.margin - (E[F][:, None] - E[S][None, :])).mean()
                intra = sp(-(s[Bt] - s[At])).mean() if len(a) else torch.zeros((), dtype=torch.float64)
                loss = inter + self.intra * intra + self.l2 * (w ** 2).sum()
                loss.backward()
                opt.step()
            self.w_ = w.detach().numpy().copy()
            self.loss_ = float(loss.detach())
        if not np.any(self.w_):
            return self._undefined("the objective left the projection at zero")
        self.defined_, self.reason_ = True, ""
        return self

    def _score_block(self, block):
        w = self.w_ / self.scale_
        out = np.empty(block.shape[0])
        for i in range(0, block.shape[0], SUB):
            out[i:i + SUB] = np.asarray(block[i:i + SUB], dtype=np.float64) @ w
        return out - float(self.mean_ @ w)

    def _arrays(self):
        return {"mean": self.mean_, "scale": self.scale_, "w": self.w_}

    def _set_arrays(self, arrays):
        self.mean_, self.scale_, self.w_ = arrays["mean"], arrays["scale"], arrays["w"]


#: supervision each ``fit_rows`` implies (tables)
SUPERVISION = {"labelled": "$\\tau$ window", "episodes": "outcome (to $\\tau$)", "trajectories": "outcome only"}


def supervision(cls: type[Monitor]) -> str:
    """What a monitor class learns from, in words (for tables)."""
    return SUPERVISION.get(cls.fit_rows, cls.fit_rows)

