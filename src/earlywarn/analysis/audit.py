"""The label audit: one sheet per episode showing what happened around its failure events, and a
reviewer's verdicts that the label stage applies.

Every number of the study rests on τ, which comes from heuristic detectors
(:mod:`earlywarn.analysis.detectors`). The ``audit`` stage draws one sheet per episode of a
collection: the goal terms' distances and the satisfied predicates over the whole episode, with
the steps where progress improved, the pauses and the events (``t_onset`` and ``t_confirm`` of
the failure marked), and two rows of frames around the onset and the confirmation: the scene as
rendered, before the shift, above the policy's shifted input (stored in the shard,
``frames.parquet``). Failed episodes come first on the index page. A reviewer who has looked at
an episode writes one row of a CSV (config ``labels.audit_file``)::

    episode_id,verdict,tau,note
    minivla/occlusion/t4/s7/r03,right,,the arm stops short of the mug at the onset
    minivla/occlusion/t4/s7/r05,right,118,onset 3 steps late       # right event, measured onset
    minivla/clean/t2/s7/r11,wrong,64,the arm was still turning the knob; it stalls at 64
    minivla/clean/t0/s7/r12,not_failure,,the soup is in the basket; LIBERO's check missed it

- ``right``: the failure event is the failure (kind and timing); ``tau`` may give the onset the
  reviewer sees (blank: the detected one), so its timing error is measured too;
- ``wrong``: the event is not the failure, or its onset is off; ``tau`` is the onset the reviewer
  sees (required). The label stage moves τ there (``labels.tau: confirm``: by the detected
  confirmation delay as well);
- ``not_failure``: the episode did not fail; it stays in the events table (``excluded``) and
  leaves the labels, so no table counts it.

A successful episode's row says whether its events (pauses, recovered drops) are right
(``right``/``wrong``; no ``tau``).

An optional column ``onset`` records the detected onset a failed episode's verdict was given on
(the sheet's). A verdict whose ``onset`` differs from the one the detectors give now (a threshold
or a rule changed since the review; or the episode succeeded here) judged another label: it is
not applied, the episode's ``audit`` reads ``stale`` and :func:`audit_figures` counts it apart,
so an audit never vouches for a label nobody looked at. Blank ``onset``: the verdict applies to
whatever is detected.

The older verdict names ``ok`` and ``exclude`` read as ``right`` and ``not_failure``.
:func:`audit_figures` gives the precision of the failure event (``right`` over every reviewed
failed episode) and the median |timing error|.
"""
from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Mapping

import numpy as np
import pandas as pd

VERDICTS = ("right", "wrong", "not_failure")
#: ``audit`` of an episode whose verdict was given on another detected onset
STALE = "stale"
ALIASES = {"ok": "right", "exclude": "not_failure"}
#: the sheets' frame columns
N_FRAMES = 6


class AuditError(ValueError):
    """The audit file is malformed or names an episode it cannot apply to."""


def read_audit_file(path: str | Path) -> pd.DataFrame:
    """The verdicts of ``path`` (columns episode_id, verdict, tau, optional note), checked:
    one-line errors name the file and row."""
    path = Path(path)
    try:
        a = pd.read_csv(path, dtype={"episode_id": str, "verdict": str, "note": str}, comment="#",
                        skipinitialspace=True)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        raise AuditError(f"labels.audit_file {path}: cannot be read as CSV ({err})") from None
    missing = {"episode_id", "verdict", "tau"} - set(a.columns)
    if missing:
        raise AuditError(f"labels.audit_file {path}: missing column(s) {', '.join(sorted(missing))} "
                         f"(columns: episode_id, verdict, tau, note)")
    if "note" not in a.columns:
        a["note"] = ""
    a["verdict"] = a["verdict"].str.strip().replace(ALIASES)
    for i, r in a.iterrows():
        if r["verdict"] not in VERDICTS:
            raise AuditError(f"labels.audit_file {path} row {i + 2}: verdict {r['verdict']!r} is not allowed "
                             f"(allowed values: {', '.join(VERDICTS)})")
        if r["verdict"] == "wrong" and pd.isna(r["tau"]):
            raise AuditError(f"labels.audit_file {path} row {i + 2}: verdict wrong needs the onset the reviewer "
                             f"sees (tau)")
    if "onset" in a.columns:
        on = pd.to_numeric(a["onset"], errors="coerce")
        bad = a["onset"].notna() & (on.isna() | (on != on.round()) | (on < 0))
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            raise AuditError(f"labels.audit_file {path} row {i + 2}: onset {a['onset'].iloc[i]!r} is not a step "
                             f"(a non-negative integer, or blank)")
        a["onset"] = on.astype("Int64")
    else:
        a["onset"] = pd.array([pd.NA] * len(a), dtype="Int64")
    dup = a["episode_id"].duplicated()
    if dup.any():
        raise AuditError(f"labels.audit_file {path}: episode {a['episode_id'][dup].iloc[0]!r} appears twice")
    return a


def apply_audit(episodes: pd.DataFrame, audit: pd.DataFrame | None, path: str = "",
                tau: str = "onset") -> tuple[pd.DataFrame, dict]:
    """``episodes`` (with the detectors' columns, :func:`earlywarn.analysis.detectors.failure_times`)
    with the verdicts applied. Every episode gets ``tau_detected`` (the detectors' τ), ``audit``
    (its verdict or None), ``audit_tau`` (a reviewed failed episode's onset as the reviewer sees
    it), ``timing_error`` (``audit_tau`` − the detected onset) and ``excluded``. ``wrong`` moves
    ``failure_t`` to ``audit_tau`` (with ``tau = "confirm"``: plus the detected confirmation
    delay); ``not_failure`` sets ``excluded`` (the label stage leaves the episode out). A verdict
    given on another detected onset (its ``onset``) is not applied: ``audit`` = ``stale``.
    Verdicts naming episodes of other collections are ignored (one audit file serves the whole
    study).

    Returns ``(episodes, summary)``; summary counts the verdicts that applied here (and the
    stale ones, ``stale``)."""
    eps = episodes.copy()
    eps["tau_detected"] = eps["failure_t"]
    eps["audit"] = None
    eps["audit_tau"] = pd.array([pd.NA] * len(eps), dtype="Int64")
    eps["timing_error"] = pd.array([pd.NA] * len(eps), dtype="Int64")
    eps["excluded"] = False
    summary = {v: 0 for v in VERDICTS} | {STALE: 0}
    if audit is None or not len(audit):
        return eps, summary
    here = audit[audit["episode_id"].isin(set(eps["episode_id"]))]
    idx = eps.reset_index().set_index("episode_id")["index"]
    for r in here.itertuples():
        i = idx[r.episode_id]
        failed = not bool(eps.at[i, "success"])
        given = getattr(r, "onset", pd.NA)
        if not pd.isna(given) and (not failed or pd.isna(eps.at[i, "tau_onset"])
                                   or int(given) != int(eps.at[i, "tau_onset"])):
            eps.at[i, "audit"] = STALE                 # judged another onset (or a failure): not applied
            summary[STALE] += 1
            continue
        if not failed and (r.verdict == "not_failure" or not pd.isna(r.tau)):
            raise AuditError(f"labels.audit_file {path}: episode {r.episode_id!r} succeeded: its verdict is right or "
                             f"wrong (its events), with no tau")
        if failed and not pd.isna(r.tau):
            n, t = int(eps.at[i, "n_steps"]), float(r.tau)
            if not (t == int(t) and 0 <= t < n):
                raise AuditError(f"labels.audit_file {path}: episode {r.episode_id!r} tau = {r.tau} is outside "
                                 f"[0, {n}) (n_steps)")
        if failed and r.verdict in ("right", "wrong") and not pd.isna(eps.at[i, "tau_onset"]):
            onset = int(eps.at[i, "tau_onset"])
            seen = onset if pd.isna(r.tau) else int(r.tau)
            eps.at[i, "audit_tau"] = seen
            eps.at[i, "timing_error"] = seen - onset
            if r.verdict == "wrong":
                delay = int(eps.at[i, "tau_confirm"]) - onset if tau == "confirm" else 0
                eps.at[i, "failure_t"] = min(seen + delay, int(eps.at[i, "n_steps"]) - 1)
        eps.at[i, "audit"] = r.verdict
        eps.at[i, "excluded"] = r.verdict == "not_failure"
        summary[r.verdict] += 1
    return eps, summary


def audit_figures(events: pd.DataFrame) -> dict:
    """Reviewed episodes, the failure event's precision (``right`` over every reviewed failed
    episode) and the median |timing error| (over reviewed failed episodes with an onset) of an
    events table (the events stage's, verdicts applied); stale verdicts are counted apart
    (``stale``) and in none of the others."""
    events = events.assign(**{c: events[c] if c in events.columns else None for c in ("audit", "timing_error")})
    stale = int((events["audit"] == STALE).sum())
    events = events[events["audit"] != STALE]
    failed = events[~events["success"].astype(bool)]
    rev_f = failed[failed["audit"].notna()]
    err = pd.to_numeric(rev_f["timing_error"], errors="coerce").dropna().abs()
    n = len(rev_f)
    return {"reviewed_failed": int(n),
            "reviewed_success": int(events.loc[events["success"].astype(bool), "audit"].notna().sum()),
            **{v: int((rev_f["audit"] == v).sum()) for v in VERDICTS},
            "precision": float((rev_f["audit"] == "right").sum() / n) if n else float("nan"),
            "median_abs_timing_error": float(err.median()) if len(err) else float("nan"),
            "stale": stale}


# ---------------------------------------------------------------------------------------------
# sheets
# ---------------------------------------------------------------------------------------------
def sheet_steps(e: Mapping, n_steps: int, n_frames: int = N_FRAMES) -> list[int]:
    """The steps a sheet's frames show: for a failed episode 20 and 10 steps before the onset,
    the onset, 10 after, the confirmation and the last step; for a successful one, evenly over
    the episode, the last step included (with the onsets of its first two pauses). Clipped to the episode, sorted, unique."""
    last = int(n_steps) - 1
    if not pd.isna(e.get("tau_onset")):
        on, conf = int(e["tau_onset"]), int(e["tau_confirm"])
        want = [on - 20, on - 10, on, on + 10, conf, last]
    else:
        pauses = [int(ev["t_onset"]) for ev in json.loads(e.get("events") or "[]") if ev["kind"] == "pause"]
        even = np.linspace(0, last, n_frames - len(pauses[:2])).round().astype(int).tolist()
        want = even + pauses[:2]
    return sorted({min(max(int(t), 0), last) for t in want})


def _progress_panel(ax, ew, improved, e: Mapping, events: list) -> None:
    t = np.arange(ew.n)
    colors = ["#1b6ca8", "#c0392b", "#27ae60", "#8e44ad", "#d35400", "#7f8c8d"]
    for j, term in enumerate(ew.terms):
        c = colors[j % len(colors)]
        what = " ".join(term["pred"][:3])
        ax.plot(t, ew.dist[j], color=c, lw=1.4, label=f"g{term['i']} {what}: dist ({term.get('unit', 'm')})")
        ax.plot(t, ew.reach[j], color=c, lw=0.9, ls="--", label=f"g{term['i']}: hand to it (m)")
    top = max(float(np.nanmax(ew.dist)) if ew.dist.size else 0.0, float(np.nanmax(ew.reach)) if ew.reach.size else 0.0,
              0.05)
    ax.set_ylim(0, top * 1.08)
    imp = np.flatnonzero(improved)
    ax.plot(imp, np.full(len(imp), top * 0.02), "|", color="black", ms=6, label="progress improved")
    for ev in events:
        if ev["kind"] == "pause":
            ax.axvspan(ev["t_onset"], ev["t_end"], color="#999999", alpha=0.18, lw=0)
        elif ev["kind"] in ("drop", "wrong_object"):
            ax.plot([ev["t_onset"]], [top * 0.95], "v", color="#6c3483", ms=7)
            ax.annotate(f"{ev['kind']} {ev.get('object', '')}" + (" (recovered)" if ev["recovered"] else ""),
                        (ev["t_onset"], top * 0.95), fontsize=6, xytext=(3, -9), textcoords="offset points")
    if not pd.isna(e.get("tau_onset")):
        ax.axvline(int(e["tau_onset"]), color="#b00020", lw=1.6, label=f"onset {int(e['tau_onset'])}")
        ax.axvline(int(e["tau_confirm"]), color="#e67e22", lw=1.2, ls="--", label=f"confirm {int(e['tau_confirm'])}")
    lv = ax.twinx()
    lv.step(t, ew.sat.sum(axis=0), where="post", color="#2c3e50", lw=1.0, alpha=0.7)
    lv.set_ylim(-0.1, len(ew.terms) + 0.3)
    lv.set_yticks(range(len(ew.terms) + 1))
    lv.set_ylabel("predicates satisfied", fontsize=7)
    lv.tick_params(labelsize=6)
    ax.set_xlim(0, max(ew.n - 1, 1))
    ax.set_xlabel("step t", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.legend(fontsize=5.5, ncol=3, loc="upper right", framealpha=0.85)


def sheet(shard, ew, improved, e: Mapping, title: str, out: str | Path) -> None:
    """One JPEG sheet of episode ``e`` (an events-table row): the progress panel, then the scene
    before the shift and the policy's input at :func:`sheet_steps`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = sheet_steps(e, ew.n)
    st = shard.steps[shard.steps["episode_id"] == e["episode_id"]]
    row_of = dict(zip(st["t"].astype(int), st["row"].astype(int)))
    rows = [row_of[t] for t in steps]
    scene, seen = shard.frames(rows, scene=True), shard.frames(rows)
    events = json.loads(e.get("events") or "[]")
    at = {}
    for ev in events:
        for key, name in (("t_onset", "onset"), ("t_confirm", "confirm")):
            at.setdefault(int(ev[key]), []).append(f"{ev['kind']} {name}")
    fig = plt.figure(figsize=(11, 6.4))
    gs = fig.add_gridspec(3, N_FRAMES, height_ratios=[1.35, 1, 1], hspace=0.35, wspace=0.05)
    _progress_panel(fig.add_subplot(gs[0, :]), ew, improved, e, events)
    onset = None if pd.isna(e.get("tau_onset")) else int(e["tau_onset"])
    for k, (t, a, b) in enumerate(zip(steps, scene, seen)):
        for r, (img, what) in enumerate(((a, "scene"), (b, "policy input"))):
            ax = fig.add_subplot(gs[1 + r, k])
            ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                lab = f"t={t}" + (f" ({t - onset:+d})" if onset is not None else "")
                if t in at:
                    lab += "\n" + ", ".join(sorted(set(at[t])))
                ax.set_title(lab, fontsize=6.5, color="#b00020" if t == onset else "black")
            if k == 0:
                ax.set_ylabel(what, fontsize=7)
    fig.suptitle(title, fontsize=8)
    fig.savefig(out, dpi=90, pil_kwargs={"quality": 80}, metadata=None)
    plt.close(fig)


def sheet_name(episode_id: str) -> str:
    return episode_id.replace("/", "_") + ".jpg"


def audit_collection(ts, events: pd.DataFrame, collection: str, params, index: str | Path,
                     sheets: str | Path) -> dict:
    """A sheet of every episode of the :class:`~earlywarn.traces.traceset.TraceSet` ``ts`` (whose
    shards store frames) into directory ``sheets`` and their index page ``index``; ``events``
    is the events stage's table of the same episodes (verdicts applied), ``params`` the
    detectors' :class:`~earlywarn.analysis.detectors.DetectorParams` (for the progress marks).

    Returns a summary ({"failed", "successful", "sheets", "kinds": {kind: n}})."""
    from earlywarn.analysis.detectors import episode_worlds, progress_steps
    from earlywarn.traces.shard import read_shard

    sheets = Path(sheets)
    sheets.mkdir(parents=True, exist_ok=True)
    worlds = episode_worlds(ts)
    shards = {str(p): read_shard(p, verify=["episodes.parquet", "steps.parquet"]) for p in ts.paths}
    ev = events.copy()
    ev["_failed"] = ~ev["success"].astype(bool)
    ev = ev.sort_values(["_failed", "task_id", "shift", "reset_id"], ascending=[False, True, True, True])
    rows, kinds = [], {}
    for e in ev.to_dict("records"):
        eid = e["episode_id"]
        ew = worlds[eid]
        kind = e["failure_kind"] if e["_failed"] else "success"
        tau = "" if pd.isna(e["tau_onset"]) else f"onset {int(e['tau_onset'])}, confirm {int(e['tau_confirm'])}"
        title = (f"{eid} | task {e['task_id']}, scene {e['reset_id']}, {e['shift']} | {kind}"
                 f"{' (' + tau + ')' if tau else ''} | {int(e['n_steps'])} steps")
        sheet(shards[str(e["shard_path"])], ew, progress_steps(ew, params), e, title, sheets / sheet_name(eid))
        kinds[kind] = kinds.get(kind, 0) + 1
        rows.append((eid, e["shift"], int(e["task_id"]), int(e["reset_id"]), kind, tau, int(e["n_steps"]),
                     int(e.get("n_pauses") or 0), e.get("audit") or ""))
    body = "\n".join(
        f"<tr id='{html.escape(eid)}'><td>{html.escape(eid)}</td><td>{sh_}</td><td>{task}</td><td>{reset}</td>"
        f"<td>{kind}</td><td>{tau}</td><td>{n}</td><td>{np_}</td><td>{verdict}</td></tr>\n"
        f"<tr><td colspan=9><img src='{sheets.name}/{sheet_name(eid)}' alt='{html.escape(eid)}' width=100%></td></tr>"
        for eid, sh_, task, reset, kind, tau, n, np_, verdict in rows)
    n_failed = sum(k != "success" for k in (r[4] for r in rows))
    kinds_txt = ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())) or "none"
    Path(index).write_text(f"""<!doctype html>
<html><head><meta charset="utf-8"><title>label audit: {html.escape(collection)}</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:auto}} td{{padding:2px 6px;font-size:13px}}
tr:nth-child(4n+1){{background:#f3f3f3}}</style></head><body>
<h1>Label audit: collection {html.escape(collection)}</h1>
<p>{len(rows)} episodes, {n_failed} failed ({kinds_txt}); failed episodes first. Each sheet shows the
goal terms over the episode (solid: the distance left to satisfy each goal predicate; dashed: the hand's
distance to what it must move; black ticks: steps where the best-so-far progress improved; grey: pauses
the episode recovered from; red: the failure's onset, orange: its confirmation), then the scene before the
shift above the policy's input at the steps named. To record a verdict, add a row to the CSV named by
<code>labels.audit_file</code> (columns <code>episode_id,verdict,tau,note</code>; verdict right | wrong |
not_failure; tau: the onset you see, required for wrong).</p>
<table><tr><th>episode</th><th>shift</th><th>task</th><th>scene</th><th>outcome</th><th>&tau;</th><th>steps</th>
<th>pauses</th><th>verdict</th></tr>
{body}
</table></body></html>
""")
    return {"failed": n_failed, "successful": len(rows) - n_failed, "sheets": len(rows), "kinds": kinds}
