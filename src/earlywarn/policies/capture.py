"""Every-layer activation capture at ``mlp.down_proj`` (the input of the MLP down projection).

A forward pre-hook on ``layers[i].mlp.down_proj`` sees the (batch, positions, d) input of every
decoding pass. Generation calls it once per pass; only the last pass is kept, and its
positions are averaged (usually one position: the last action token's state).

The hook itself does no device work: it keeps a reference to the input tensor (overwriting
the previous pass's). :meth:`ActivationCapture.collect` then reduces all layers on the
device (one stack and one cast for a one-position last pass), and does ONE device-to-host copy
per policy step into a reused page-locked buffer, so capturing all 32 layers of a 7B decoder
costs two small kernels and a single ~0.7 MB transfer per step (measured:
``benchmarks/capture_gpu.py``, results in ``benchmarks/results/capture_gpu.md``).

Works unchanged with :class:`earlywarn.policies.openvla.fastdecode.FastActionDecoder`: after each CUDA-graph
replay that decoder calls these pre-hooks with the graph's static buffers, so the kept
reference points at what the replay just wrote. (``passes`` counts hook calls, so it stays
right there too.)

Usage::

    with ActivationCapture(policy.decoder_layers(), layers=[0, 1, 2]) as cap:
        for step in episode:
            cap.reset()
            action = policy.act(img, instruction)
            acts = cap.collect()          # (n_layers, d) float16 numpy, rows in `layers` order

A batched decode of several environments (``Policy.act_envs``) reads the same hooks per batch
row instead: ``cap.collect_rows(rows, valid)`` → (b, n_layers, d), each row the mean over its own
real positions of the last pass (padding rows and positions left out).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

SITE = "mlp.down_proj"


def resolve_site(layer_module: torch.nn.Module, site: str = SITE) -> torch.nn.Module:
    mod = layer_module
    for part in site.split("."):
        if not hasattr(mod, part):
            raise AttributeError(f"capture: decoder layer has no submodule {site!r} (missing {part!r})")
        mod = getattr(mod, part)
    return mod


def find_decoder_layers(model: torch.nn.Module) -> torch.nn.ModuleList:
    """``model.language_model.model.layers`` (OpenVLA's and the mini-VLA's path)."""
    try:
        return model.language_model.model.layers
    except AttributeError:
        raise AttributeError("capture: model has no language_model.model.layers") from None


def resolve_layers(requested, n_layers: int) -> list[int]:
    """``"all"`` or a list of indices → sorted list, checked against ``n_layers``."""
    if requested == "all" or requested is None:
        return list(range(n_layers))
    out = sorted(int(i) for i in requested)
    bad = [i for i in out if not 0 <= i < n_layers]
    if bad:
        raise ValueError(f"capture.layers has layer {bad[0]}, the policy has layers 0..{n_layers - 1}")
    return out


class ActivationCapture:
    """Forward pre-hooks on ``site`` of the chosen decoder layers.

    Parameters
    ----------
    decoder_layers : the ``ModuleList`` of decoder layers.
    layers : indices to capture, or ``"all"``.
    site : dotted submodule path inside a layer whose *input* is captured.

    Hooks are registered on ``__enter__`` and removed on ``__exit__``, also when the body
    raises.
    """

    def __init__(self, decoder_layers: torch.nn.ModuleList, layers="all", site: str = SITE):
        self.layers = resolve_layers(layers, len(decoder_layers))
        self.site = site
        self._modules = [resolve_site(decoder_layers[i], site) for i in self.layers]
        self.d = int(getattr(self._modules[0], "in_features", 0)) if self._modules else 0
        self._last: list = [None] * len(self.layers)
        self._handles: list = []
        self._host: dict = {}  # page-locked staging buffers for CUDA collects, by shape
        self.passes = 0  # decoding passes seen by the first hooked layer since reset()

    # -- hook management -------------------------------------------------------------
    def _make_hook(self, slot: int):
        last = self._last

        def hook(module, args):
            last[slot] = args[0]
            if slot == 0:
                self.passes += 1
        return hook

    def __enter__(self) -> "ActivationCapture":
        if self._handles:
            raise RuntimeError("capture: hooks already registered")
        try:
            for slot, mod in enumerate(self._modules):
                self._handles.append(mod.register_forward_pre_hook(self._make_hook(slot)))
        except BaseException:
            self.remove()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.remove()

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()
        self._last[:] = [None] * len(self.layers)

    @property
    def active(self) -> bool:
        return bool(self._handles)

    # -- per step --------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous step's passes (call before each policy step)."""
        self._last[:] = [None] * len(self.layers)
        self.passes = 0

    def _check_passes(self) -> None:
        if any(x is None for x in self._last):
            missing = [self.layers[i] for i, x in enumerate(self._last) if x is None]
            raise RuntimeError(f"capture: no forward pass reached layers {missing} since reset()")

    def collect_tensor(self) -> torch.Tensor:
        """(n_layers, d) float16 tensor on the model's device: the last pass of each layer,
        averaged over its positions (and batch element 0).

        When every layer's last input has the same shape (always, in decoding) the reduction is
        one stack and one cast for all layers together (plus a float32 mean when the last pass
        had several positions)."""
        self._check_passes()
        xs = self._last
        with torch.no_grad():
            x0 = xs[0]
            if all(x.shape == x0.shape and x.dtype == x0.dtype and x.device == x0.device for x in xs):
                t = torch.stack(xs)[:, 0].reshape(len(xs), -1, x0.shape[-1])  # (n_layers, positions, d)
                if t.shape[1] == 1:      # one position: the mean is the value itself
                    return t[:, 0].to(torch.float16)
                return t.float().mean(1).to(torch.float16)
            rows = [x[0].reshape(-1, x.shape[-1]).float().mean(0) for x in xs]
            return torch.stack(rows).to(torch.float16)

    def collect_rows_tensor(self, rows=None, valid=None) -> torch.Tensor:
        """(b, n_layers, d) float16 tensor on the model's device: per batch row of the last
        pass, the mean over that row's REAL positions, for every hooked layer.

        Parameters
        ----------
        rows : batch rows of the last pass to return, in this order (a sequence of ints; None:
            all rows). A batched decode of several environments keeps its padding rows out of
            the result this way.
        valid : None (every position of the last pass is real: always so in a decode with the
            KV cache, whose last pass is one token per row) or a (B, P) bool/0-1 tensor marking
            the real positions of each row of the last pass (left padding = False). Padding
            positions never enter the mean.

        Row ``i`` of ``collect_rows_tensor([i])`` equals :meth:`collect_tensor` of a batch
        whose element 0 is that row."""
        self._check_passes()
        xs = self._last
        with torch.no_grad():
            x0 = xs[0]
            if not all(x.shape == x0.shape for x in xs):
                raise RuntimeError("capture: the hooked layers saw last passes of different shapes")
            B = x0.shape[0]
            t = torch.stack(xs).reshape(len(xs), B, -1, x0.shape[-1])       # (n_layers, B, P, d)
            idx = list(range(B)) if rows is None else [int(r) for r in rows]
            if any(not 0 <= r < B for r in idx):
                raise IndexError(f"capture: rows {idx} outside the last pass's batch of {B}")
            sel = torch.as_tensor(idx, dtype=torch.long, device=t.device)
            t = t.index_select(1, sel)                                      # (n_layers, b, P, d)
            if valid is None:
                red = t[:, :, 0] if t.shape[2] == 1 else t.float().mean(2)
            else:
                m = torch.as_tensor(valid, device=t.device)
                if tuple(m.shape) != (B, t.shape[2]):
                    raise ValueError(f"capture: valid mask of shape {tuple(m.shape)}, the last pass is "
                                     f"(B, P) = ({B}, {t.shape[2]})")
                m = m.index_select(0, sel).to(torch.float32)                # (b, P)
                n = m.sum(1)
                if bool((n == 0).any()):
                    raise ValueError("capture: a selected row has no real position in the last pass")
                red = (t.float() * m[None, :, :, None]).sum(2) / n[None, :, None]
            return red.transpose(0, 1).to(torch.float16)                     # (b, n_layers, d)

    def collect_rows(self, rows=None, valid=None, out: np.ndarray | None = None) -> np.ndarray:
        """(b, n_layers, d) float16 numpy: :meth:`collect_rows_tensor` in ONE device-to-host copy
        (through a reused page-locked buffer on CUDA); ``out`` (same shape) is filled if given."""
        return self._to_host(self.collect_rows_tensor(rows, valid), out)

    def collect(self, out: np.ndarray | None = None) -> np.ndarray:
        """(n_layers, d) float16 numpy array; ``out`` (same shape) is filled if given.

        On CUDA this is one copy into a reused page-locked host buffer, then one stream
        synchronisation (the only one the capture adds to a policy step)."""
        return self._to_host(self.collect_tensor(), out)

    def _to_host(self, t: torch.Tensor, out: np.ndarray | None) -> np.ndarray:
        if t.device.type == "cuda":
            host = self._host.get(tuple(t.shape))
            if host is None:
                host = self._host[tuple(t.shape)] = torch.empty(t.shape, dtype=torch.float16, pin_memory=True)
            host.copy_(t, non_blocking=True)
            torch.cuda.current_stream(t.device).synchronize()
            arr = host.numpy()
        else:
            arr = t.to("cpu").numpy()
        if out is not None:
            out[...] = arr
            return out
        return arr.copy()


def capture_layers_once(decoder_layers: torch.nn.ModuleList, layers: Sequence[int], fn, site: str = SITE):
    """Run ``fn()`` with capture on; returns ``(fn's result, (n_layers, d) float16 array)``."""
    with ActivationCapture(decoder_layers, layers, site) as cap:
        result = fn()
        return result, cap.collect()
