"""The label audit: contact sheets of what the policy saw around each failure time, and a
human verdict that the label stage applies.

Every number of the study rests on τ, the logged failure time, which comes from heuristic
detectors. The ``audit`` stage draws, for every failed episode of a collection, the policy's own
input frames (stored in the shard, ``frames.parquet``) from τ−K to τ+5, every few steps, each
with its step and the detector events there, into one contact sheet, plus an index page per
collection. A person who finds a τ wrong writes a CSV (config ``labels.audit_file``)::

    episode_id,verdict,tau
    minivla/occlusion/t4/s7/r03,wrong,112      # the corrected failure step
    minivla/clean/t4/s7/r11,exclude,           # leave the episode out of the study
    minivla/occlusion/t4/s7/r05,ok,            # looked at, τ confirmed

which the label stage applies (:func:`apply_audit`) and records in provenance; ``tab_success``
says how many failures were audited.
"""
from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

VERDICTS = ("ok", "wrong", "exclude")
#: frames after τ on a sheet
AFTER = 5


class AuditError(ValueError):
    """The audit file is malformed or names an episode it cannot apply to."""


def read_audit_file(path: str | Path) -> pd.DataFrame:
    """The verdicts of ``path`` (columns episode_id, verdict, tau), checked: one-line errors name
    the file and row."""
    path = Path(path)
    try:
        a = pd.read_csv(path, dtype={"episode_id": str, "verdict": str}, comment="#", skipinitialspace=True)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        raise AuditError(f"labels.audit_file {path}: cannot be read as CSV ({err})") from None
    missing = {"episode_id", "verdict", "tau"} - set(a.columns)
    if missing:
        raise AuditError(f"labels.audit_file {path}: missing column(s) {', '.join(sorted(missing))} "
                         f"(columns: episode_id, verdict, tau)")
    a["verdict"] = a["verdict"].str.strip()
    for i, r in a.iterrows():
        if r["verdict"] not in VERDICTS:
            raise AuditError(f"labels.audit_file {path} row {i + 2}: verdict {r['verdict']!r} is not allowed "
                             f"(allowed values: {', '.join(VERDICTS)})")
        if r["verdict"] == "wrong" and pd.isna(r["tau"]):
            raise AuditError(f"labels.audit_file {path} row {i + 2}: verdict wrong needs the corrected tau")
    dup = a["episode_id"].duplicated()
    if dup.any():
        raise AuditError(f"labels.audit_file {path}: episode {a['episode_id'][dup].iloc[0]!r} appears twice")
    return a


def apply_audit(episodes: pd.DataFrame, audit: pd.DataFrame | None, path: str = "") -> tuple[pd.DataFrame, dict]:
    """``episodes`` with the verdicts applied: ``wrong`` replaces ``failure_t`` (in [0, n_steps)
    of a failed episode), ``exclude`` drops the episode, ``ok`` keeps it; every episode gets
    ``tau_detected`` (the detectors' τ) and ``audit`` (its verdict or None). Verdicts naming
    episodes of other collections are ignored (one audit file serves the whole study).

    Returns ``(episodes, summary)``; summary counts the verdicts that applied here.
    """
    eps = episodes.copy()
    eps["tau_detected"] = eps["failure_t"]
    eps["audit"] = None
    summary = {"ok": 0, "wrong": 0, "exclude": 0}
    if audit is None or not len(audit):
        return eps, summary
    here = audit[audit["episode_id"].isin(set(eps["episode_id"]))]
    idx = eps.reset_index().set_index("episode_id")["index"]
    for r in here.itertuples():
        i = idx[r.episode_id]
        if r.verdict == "wrong":
            n, tau = int(eps.at[i, "n_steps"]), float(r.tau)
            if bool(eps.at[i, "success"]):
                raise AuditError(f"labels.audit_file {path}: episode {r.episode_id!r} succeeded, it has no tau to correct")
            if not (tau == int(tau) and 0 <= tau < n):
                raise AuditError(f"labels.audit_file {path}: episode {r.episode_id!r} tau = {r.tau} is outside "
                                 f"[0, {n}) (n_steps)")
            eps.at[i, "failure_t"] = int(tau)
        eps.at[i, "audit"] = r.verdict
        summary[r.verdict] += 1
    eps = eps[eps["audit"] != "exclude"].reset_index(drop=True)
    return eps, summary


def sheet_steps(tau: int, n_steps: int, K: int, n_frames: int = 12) -> list[int]:
    """The steps a contact sheet shows: from τ−K to τ+AFTER (within the episode), every few steps
    so that about ``n_frames`` fit, always including τ itself."""
    lo, hi = max(0, int(tau) - int(K)), min(int(n_steps) - 1, int(tau) + AFTER)
    every = max(1, int(np.ceil((hi - lo + 1) / n_frames)))
    steps = set(range(lo, hi + 1, every)) | {int(tau)}
    return sorted(steps)


def contact_sheet(frames: Sequence[np.ndarray], steps: Sequence[int], tau: int, events: Mapping[int, str],
                  title: str, out: str | Path) -> None:
    """One PNG: ``frames`` (the policy's images at ``steps``) in a row-major grid, each titled
    with its step (t − τ) and any detector event at that step; τ's frame framed in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(6, len(frames))
    rows = int(np.ceil(len(frames) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(1.9 * cols, 2.1 * rows + 0.4), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, img, t in zip(axes.ravel(), frames, steps):
        ax.imshow(img)
        label = f"t={t} ({t - tau:+d})"
        if t in events:
            label += f"\n{events[t]}"
        ax.set_title(label, fontsize=7, color="#b00020" if t == tau else "black")
        if t == tau:
            for side in ax.spines.values():
                side.set_visible(True)
                side.set_color("#b00020")
                side.set_linewidth(2.5)
            ax.axis("on")
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110, metadata={"Software": None})
    plt.close(fig)


def _events_by_step(events_json: str) -> dict[int, str]:
    """{step: "kind[, kind]"} of an episode's detector events (the ``events`` JSON)."""
    out: dict[int, str] = {}
    for ev in json.loads(events_json or "[]"):
        t = int(ev["t"])
        out[t] = f"{out[t]}, {ev['kind']}" if t in out else ev["kind"]
    return out


def audit_collection(shards: Sequence, collection: str, K: int, index: str | Path, sheets: str | Path) -> dict:
    """Contact sheets of every failed episode of ``shards`` (:class:`~earlywarn.traces.shard.Shard`
    objects with frames) into directory ``sheets`` and their index page ``index``.

    Returns a summary ({"failed": n, "sheets": n, "kinds": {kind: n}})."""
    sheets = Path(sheets)
    sheets.mkdir(parents=True, exist_ok=True)
    rows, kinds = [], {}
    for sh in shards:
        eps = sh.episodes[~sh.episodes["success"].astype(bool) & sh.episodes["failure_t"].notna()]
        for e in eps.itertuples():
            tau, n = int(e.failure_t), int(e.n_steps)
            st = sh.steps[sh.steps["episode_id"] == e.episode_id]
            steps = sheet_steps(tau, n, K)
            row_of = dict(zip(st["t"].astype(int), st["row"].astype(int)))
            frames = sh.frames([row_of[t] for t in steps])
            name = e.episode_id.replace("/", "_") + ".png"
            title = (f"{e.episode_id} | task {e.task_id}, reset {e.reset_id}, {e.shift} | "
                     f"{e.failure_kind} at tau={tau} of {n} steps | K={K}")
            contact_sheet(frames, steps, tau, _events_by_step(e.events), title, sheets / name)
            kinds[e.failure_kind] = kinds.get(e.failure_kind, 0) + 1
            rows.append((e.episode_id, e.shift, int(e.task_id), int(e.reset_id), e.failure_kind, tau, n, name))
    body = "\n".join(
        f"<tr><td>{html.escape(eid)}</td><td>{sh_}</td><td>{task}</td><td>{reset}</td><td>{kind}</td>"
        f"<td>{tau}</td><td>{n}</td></tr>\n<tr><td colspan=7><img src='{Path(sheets).name}/{png}' "
        f"alt='{html.escape(eid)}' width=100%></td></tr>"
        for eid, sh_, task, reset, kind, tau, n, png in rows)
    kinds_txt = ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())) or "none"
    Path(index).write_text(f"""<!doctype html>
<html><head><meta charset="utf-8"><title>label audit: {html.escape(collection)}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto}} td{{padding:2px 6px;font-size:13px}}
tr:nth-child(4n+1){{background:#f3f3f3}}</style></head><body>
<h1>Label audit: collection {html.escape(collection)}</h1>
<p>{len(rows)} failed episodes ({kinds_txt}). Each sheet shows what the policy saw (its input image,
after the shift) from &tau;&minus;{K} to &tau;+{AFTER}, with the step, t&minus;&tau; and the detector
events; &tau;'s frame is framed in red. To correct a failure time, list the episode in a CSV named by
<code>labels.audit_file</code> (columns <code>episode_id,verdict,tau</code>; verdict ok | wrong | exclude;
tau: the corrected step for wrong).</p>
<table><tr><th>episode</th><th>shift</th><th>task</th><th>reset</th><th>kind</th><th>&tau;</th><th>steps</th></tr>
{body}
</table></body></html>
""")
    return {"failed": len(rows), "sheets": len(rows), "kinds": kinds}
