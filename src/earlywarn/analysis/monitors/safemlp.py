"""A learned baseline in the style of SAFE (Gu et al. 2025, SAFE-MLP): a one-hidden-layer MLP on
one layer's activations, trained from episode outcomes with a cumulative-score objective and
scored max-so-far (``safemlp``). Not a reimplementation: the loss is our reading of that recipe.
Fitted deterministically (a fixed seed, one thread, float64 full-batch Adam in torch, imported
only when it is fitted) at the layers ``baselines.layers`` names."""
from __future__ import annotations

import numpy as np

from earlywarn.analysis.monitors.base import SUB, Monitor, MonitorMeta, _one_thread, _outcome_rows, register_monitor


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
    role = "learned"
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
