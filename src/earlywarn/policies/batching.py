"""Helpers of the per-environment batched decode (``Policy.act_envs``): rows of different
prefix length share one decode by LEFT padding.

A row's prefix (its embeddings, ``(1, L_b, H)``) is right-aligned in a ``(B, L_max, H)`` batch;
the ``L_max - L_b`` padding positions on its left are zero vectors with attention mask 0, so no
real position attends to them, and the position ids of the real positions start at 0 as in the
row's own decode (:func:`positions`). Every later pass appends one real token per row, so the
final decoding pass (the one the activation capture keeps) has no padding at all.
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch


def left_pad(rows: Sequence[torch.Tensor]) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Per-row prefixes ``(1, L_b, H)`` (or ``(L_b, H)``) → ``(x, mask)``: ``x`` (B, L_max, H)
    with each row right-aligned and zeros on its left, ``mask`` (B, L_max) int64 (1 = real
    position), or ``mask = None`` when every row has the same length (no padding: the
    batch is ``torch.cat`` of the rows)."""
    rows = [r[0] if r.dim() == 3 else r for r in rows]
    if not rows:
        raise ValueError("left_pad: no rows")
    if any(r.dim() != 2 or r.shape[1] != rows[0].shape[1] for r in rows):
        raise ValueError(f"left_pad: rows must be (L, H) with one H, got {[tuple(r.shape) for r in rows]}")
    lengths = [int(r.shape[0]) for r in rows]
    if len(set(lengths)) == 1:
        return torch.stack(rows), None
    L = max(lengths)
    x = rows[0].new_zeros((len(rows), L, rows[0].shape[1]))
    mask = torch.zeros((len(rows), L), dtype=torch.long, device=rows[0].device)
    for i, r in enumerate(rows):
        x[i, L - r.shape[0]:] = r
        mask[i, L - r.shape[0]:] = 1
    return x, mask


def positions(mask: torch.Tensor) -> torch.Tensor:
    """(B, L) 0/1 attention mask → (B, L) int64 position ids: 0, 1, ... over each row's real
    positions (padding positions get 0; they are masked anyway). The same rule as
    transformers' ``prepare_inputs_for_generation``."""
    return (mask.long().cumsum(-1) - 1).clamp(min=0)


def length_groups(lengths: Sequence[int]) -> list[tuple[int, list[int]]]:
    """Row indices grouped by prefix length, groups in order of first appearance:
    ``[(L, [rows...]), ...]`` (deterministic for a given list)."""
    groups: dict[int, list[int]] = {}
    for i, n in enumerate(lengths):
        groups.setdefault(int(n), []).append(i)
    return list(groups.items())
