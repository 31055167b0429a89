"""Source format ``native``: the documented format for a user's own rollouts (``docs/external.md``).

A folder (``source.path``) with

* ``episodes.csv`` or ``episodes.parquet``: one row per episode, columns ``episode_id``,
  ``task`` (a name or an integer id), ``success`` (true/false or 1/0), and optionally
  ``failure_t`` (the failure's step, empty for successes and for failures without a time),
  ``failure_kind``, ``instruction``, ``seed`` and ``length`` (checked against the steps);
* ``steps.csv`` or ``steps.parquet``: one row per step, columns ``episode_id``, ``t`` (0, 1, ...
  within each episode, in order) and one numeric column per named feature (every other column);
* optionally ``hidden/<site>.npy``: a float array ``(rows of the steps file, d)`` per site, in
  the steps file's row order (plain ``.npy``: read without pickle).

Task ids are the integers themselves when every ``task`` is an integer, else the position of
the name in the sorted names.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd

from earlywarn.sources.base import SourceEpisode, SourceError, need_dir, register_source

REQUIRED_EPISODE = ("episode_id", "task", "success")
OPTIONAL_EPISODE = ("failure_t", "failure_kind", "instruction", "seed", "length")


def _table_file(d: Path, stem: str) -> Path:
    found = [d / f"{stem}.{ext}" for ext in ("parquet", "csv") if (d / f"{stem}.{ext}").is_file()]
    if len(found) != 1:
        raise SourceError(f"source: {d} needs exactly one of {stem}.csv, {stem}.parquet (native), "
                          f"found {len(found)}")
    return found[0]


def files(path: Path) -> list[Path]:
    d = need_dir(Path(path), "native: episodes.csv|parquet, steps.csv|parquet, hidden/<site>.npy")
    hidden = sorted((d / "hidden").glob("*.npy")) if (d / "hidden").is_dir() else []
    return [_table_file(d, "episodes"), _table_file(d, "steps"), *hidden]


def _read_table(p: Path) -> pd.DataFrame:
    try:
        return pd.read_parquet(p) if p.suffix == ".parquet" else pd.read_csv(p, keep_default_na=True)
    except Exception as err:        # pyarrow / pandas parser errors have no common base
        raise SourceError(f"source: {p} cannot be read as a table ({type(err).__name__}: {err})") from None


def _success(v, where: str) -> bool:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    s = str(v).strip().lower()
    if s in ("true", "1", "1.0"):
        return True
    if s in ("false", "0", "0.0"):
        return False
    raise SourceError(f"source: {where}: success = {v!r} is not true/false or 1/0")


def read(path: Path) -> Iterator[SourceEpisode]:
    fe, fs, *fh = files(path)
    eps, steps = _read_table(fe), _read_table(fs)
    missing = [c for c in REQUIRED_EPISODE if c not in eps.columns]
    if missing:
        raise SourceError(f"source: {fe} has no column {missing[0]!r} (needs {', '.join(REQUIRED_EPISODE)})")
    for c in ("episode_id", "t"):
        if c not in steps.columns:
            raise SourceError(f"source: {fs} has no column {c!r}")
    eps["episode_id"] = eps["episode_id"].astype(str)
    steps["episode_id"] = steps["episode_id"].astype(str)
    dup = eps["episode_id"].duplicated()
    if dup.any():
        raise SourceError(f"source: {fe}: episode {eps['episode_id'][dup].iloc[0]!r} is listed twice")
    names = [c for c in steps.columns if c not in ("episode_id", "t")]
    for c in names:
        if not pd.api.types.is_numeric_dtype(steps[c]) or pd.api.types.is_bool_dtype(steps[c]):
            if not pd.api.types.is_bool_dtype(steps[c]):
                bad = pd.to_numeric(steps[c], errors="coerce").isna() & steps[c].notna()
                r = int(np.flatnonzero(bad.to_numpy())[0]) if bad.any() else 0
                raise SourceError(f"source: {fs} row {r} (episode {steps['episode_id'].iloc[r]!r}): feature {c!r} = "
                                  f"{steps[c].iloc[r]!r} is not a number")
    hidden = {}
    for p in fh:
        try:
            a = np.load(p, allow_pickle=False)
        except (ValueError, OSError) as err:
            raise SourceError(f"source: {p} cannot be read as a .npy array without pickle ({err})") from None
        if a.ndim != 2 or len(a) != len(steps) or not np.issubdtype(a.dtype, np.number):
            raise SourceError(f"source: {p} has shape {a.shape} dtype {a.dtype}; it must be a numeric "
                              f"({len(steps)}, d) array, one row per row of {fs.name}")
        hidden[p.stem] = a
    known = set(eps["episode_id"])
    stray = steps.loc[~steps["episode_id"].isin(known), "episode_id"]
    if len(stray):
        raise SourceError(f"source: {fs} has steps of episode {stray.iloc[0]!r}, which {fe.name} does not list")
    tasks = eps["task"]
    as_int = pd.to_numeric(tasks, errors="coerce")
    integer = as_int.notna().all() and (as_int == as_int.round()).all()
    order = {t: i for i, t in enumerate(sorted(set(tasks.astype(str))))}
    where_rows = steps.groupby("episode_id", sort=False).indices
    for i, e in enumerate(eps.itertuples(index=False)):
        d = e._asdict()
        eid = d["episode_id"]
        where = f"{fe}: episode {eid!r}"
        rows = where_rows.get(eid, np.zeros(0, np.int64))
        st = steps.iloc[rows]
        t = st["t"].to_numpy()
        if len(t) and not np.array_equal(t, np.arange(len(t))):
            raise SourceError(f"source: {fs}: episode {eid!r}'s steps are not t = 0, 1, ... in order "
                              f"(first break at its step {int(np.argmax(t != np.arange(len(t))))})")
        ft = d.get("failure_t")
        ft = None if ft is None or pd.isna(ft) else ft
        if ft is not None and float(ft) != int(float(ft)):
            raise SourceError(f"source: {where}: failure_t = {ft!r} is not an integer step")
        kind = d.get("failure_kind")
        length = d.get("length")
        yield SourceEpisode(
            file=fe, task=str(d["task"]), task_id=int(as_int.iloc[i]) if integer else order[str(d["task"])], source_id=eid, success=_success(d["success"], where),
            length=len(rows) if length is None or pd.isna(length) else int(length),
            features={n: st[n].to_numpy(np.float64) for n in names},
            hidden={s: a[rows] for s, a in hidden.items()},
            instruction="" if d.get("instruction") is None or pd.isna(d.get("instruction")) else str(d["instruction"]),
            seed=0 if d.get("seed") is None or pd.isna(d.get("seed")) else int(d["seed"]),
            failure_t=None if ft is None else int(float(ft)),
            failure_kind=None if kind is None or pd.isna(kind) else str(kind))


register_source("native", files, read, "earlywarn's own format (docs/external.md): episodes and steps tables, "
                "hidden/<site>.npy, optional failure times")
