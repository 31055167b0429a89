"""A learned baseline that needs no failure time, in the style of Hide-and-Seek (Park et al.
2026): a linear projection of one layer trained from trajectory-level success/failure only, with
an inter-trajectory and an intra-trajectory ranking objective (``taufree``). If it matches the
τ-labelled probes held out, the study's dependence on heuristic failure times is itself
measured. Not a reimplementation."""
from __future__ import annotations

import numpy as np

from earlywarn.analysis.monitors.base import SUB, Monitor, MonitorMeta, _one_thread, _outcome_rows, register_monitor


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
    role = "learned"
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
