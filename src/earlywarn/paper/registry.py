"""Every paper output, in one registry: what it is built from and by which writer.

One :class:`PaperOutput` per output (a table, or a figure in several formats): its writer, the
intermediate tables it reads (:class:`Input`: stage, protocol, horizons), the config keys that
reach it beyond the shared ones, its file formats and its report caption
(``workflow/report/<caption>``). The workflow's single ``paper`` rule builds any registered
output from this alone, and ``get_final_output()`` lists them, so a new table is one
:func:`register_output` call. Response-policy tables are generated for every registered monitor
whose ``warning_table`` is set.

A writer takes a :class:`Context` (loaded inputs, config, shift labels, output paths) and returns
the LaTeX text, or writes its files itself (figures) and returns None; it records in
``ctx.sources`` which trace shards each row came from (provenance and ``earlywarn audit``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import pandas as pd

from earlywarn.analysis.monitors import MONITORS
from earlywarn.paper import tables
from earlywarn.paper.figures import layer_figure

#: config values that reach every paper output
SHARED_KEYS = ("labels.horizon_k", "labels.band_factor", "fit.shift", "capture.layers", "paper.layers",
               "paper.protocol", "collections", "protocols")


@dataclass(frozen=True)
class Input:
    """One intermediate input of a paper output.

    stage : ``labels`` | ``metrics`` | ``warnings`` | ``monitors`` | ``bootstrap`` | ``online``.
    protocol : ``paper`` (``paper.protocol``), ``heldout``, ``sweep`` (heldout when configured,
        else the paper protocol) or, for labels only, ``all`` (every collection).
    ks : ``main`` (``labels.horizon_k``) or ``sweep`` (every K of :func:`sweep_ks`).
    """

    stage: str
    protocol: str = "paper"
    ks: str = "main"


@dataclass(frozen=True)
class PaperOutput:
    name: str
    writer: Callable[["Context"], str | None]
    inputs: Mapping[str, Input]
    keys: tuple[str, ...] = ()
    exts: tuple[str, ...] = ("tex",)
    caption: str = ""
    when: Callable[[Mapping], bool] = field(default=lambda cfg: True)

    @property
    def caption_file(self) -> str:
        return self.caption or f"{self.name}.rst"

    def files(self) -> list[str]:
        return [f"{self.name}.{e}" for e in self.exts]


#: the registered outputs by name, in registration order (see :func:`outputs` for the full list)
OUTPUTS: dict[str, PaperOutput] = {}


def register_output(name: str, writer, inputs: Mapping[str, Input], keys: Sequence[str] = (),
                    exts: Sequence[str] = ("tex",), caption: str = "", when=None) -> PaperOutput:
    """Add a paper output (see :class:`PaperOutput`); returns it."""
    out = PaperOutput(name, writer, dict(inputs), tuple(keys), tuple(exts), caption,
                      when or (lambda cfg: True))
    OUTPUTS[name] = out
    return out


def outputs(cfg: Mapping | None = None) -> dict[str, PaperOutput]:
    """Every registered output in registration order, then one warnings table per monitor with
    ``warning_table``; with ``cfg``, only those whose ``when`` holds under it."""
    out = dict(OUTPUTS)
    for kind, cls in MONITORS.items():
        if cls.warning_table:
            name = f"tab_{kind}_warnings"
            out[name] = PaperOutput(name, _warnings_writer(kind), WARNINGS_INPUTS, ("warnings",),
                                    caption="tab_warnings.rst")
    return {n: o for n, o in out.items() if cfg is None or o.when(cfg)}


def resolve_protocol(sel: str, cfg: Mapping) -> str:
    """The protocol an :class:`Input` selector names under ``cfg``."""
    if sel == "paper":
        return cfg["paper"]["protocol"]
    if sel == "sweep":
        return "heldout" if "heldout" in cfg["protocols"] else cfg["paper"]["protocol"]
    return sel


def sweep_ks(cfg: Mapping) -> list[int]:
    """Horizons of the K sweep: every K of ``labels.k_sweep`` and the study's own K."""
    return sorted(set(int(k) for k in cfg["labels"]["k_sweep"]) | {int(cfg["labels"]["horizon_k"])})


def ks_of(inp: Input, cfg: Mapping) -> list[int]:
    return sweep_ks(cfg) if inp.ks == "sweep" else [int(cfg["labels"]["horizon_k"])]


def config_keys(out: PaperOutput) -> list[str]:
    """Config keys that reach ``out``: the shared ones, its own, and its monitors' parameters."""
    mon = [k for cls in MONITORS.values() for k in cls.config_keys]
    return list(dict.fromkeys(list(SHARED_KEYS) + list(out.keys) + mon))


# ---------------------------------------------------------------------------------------------
# the writers' view of their inputs
# ---------------------------------------------------------------------------------------------
@dataclass
class Context:
    """What a writer sees: ``inputs`` {input name: [paths]}, the config subset ``cfg``, the shift
    labels, the output paths of this call, and ``sources`` to fill ({row label: [shards]})."""

    name: str
    cfg: Mapping
    inputs: Mapping[str, Sequence[str]]
    outputs: Sequence[str]
    shifts: Mapping[str, str] = field(default_factory=dict)
    sources: dict = field(default_factory=dict)

    @property
    def K(self) -> int:
        return int(self.cfg["labels"]["horizon_k"])

    @property
    def fit_shift(self) -> str:
        return self.cfg["fit"]["shift"]

    def frame(self, key: str) -> pd.DataFrame:
        """The input ``key``'s parquet files, concatenated."""
        return pd.concat([pd.read_parquet(p) for p in self.inputs[key]], ignore_index=True)

    def by_k(self, key: str) -> dict[int, pd.DataFrame]:
        """The input ``key`` read per horizon (its paths follow :func:`sweep_ks`)."""
        return {k: pd.read_parquet(p) for k, p in zip(sweep_ks(self.cfg), self.inputs[key])}

    def protocol(self, sel: str = "paper") -> str:
        return resolve_protocol(sel, self.cfg)

    def spec(self, sel: str = "paper") -> Mapping[str, str]:
        return self.cfg["protocols"][self.protocol(sel)]

    def layers(self, table: pd.DataFrame) -> list[int]:
        """The layers shown: ``paper.layers`` (or ``capture.layers``) against those ``table`` holds."""
        from earlywarn.config import resolve_layers

        return resolve_layers(self.cfg, sorted(set(table.loc[table["layer"] >= 0, "layer"])), "paper")

    def offset_cosines(self, key: str = "monitors") -> dict[int, float]:
        """{layer: cosine of the mean direction (fold ``all``) with the shift-vs-clean offset}
        from the input ``key``'s monitors (the fit stage's diagnostic)."""
        from earlywarn.analysis.monitors import load_monitors

        return {int(m.meta.layer): float(m.meta.diagnostics.get("cosine_shift_offset", float("nan")))
                for p in self.inputs.get(key, []) for m in load_monitors(p)
                if m.kind == "direction" and m.meta.fold == "all"}

    def transfer_layer(self, layers: Sequence[int]) -> int:
        t = self.cfg.get("paper", {}).get("transfer_layer", "deepest")
        if t == "deepest":
            return max(layers)
        if int(t) not in layers:
            from earlywarn.config import ConfigError

            raise ConfigError(f"config: paper.transfer_layer = {t} is not among the shown layers "
                              f"(allowed values: deepest, {', '.join(map(str, layers))})")
        return int(t)


# ---------------------------------------------------------------------------------------------
# writers
# ---------------------------------------------------------------------------------------------
def _success(ctx: Context) -> str:
    labels = ctx.frame("labels")
    eps = labels.drop_duplicates("episode_id")
    verdicts = eps["audit"].value_counts().to_dict() if "audit" in eps.columns else {}
    excluded = 0
    for p in ctx.inputs["labels"]:                 # excluded episodes are gone: their count is in provenance
        side = Path(str(p) + ".prov.json")
        if side.is_file():
            excluded += int(json.loads(side.read_text()).get("audit", {}).get("exclude", 0))
    audit = {"file": ctx.cfg["labels"].get("audit_file"), "failed": int((~eps["success"].astype(bool)).sum()),
             "ok": int(verdicts.get("ok", 0)), "wrong": int(verdicts.get("wrong", 0)), "exclude": excluded}
    return tables.tab_success(labels, list(ctx.cfg["collections"]), ctx.sources, ctx.shifts, audit)


def _layer_performance(ctx: Context) -> str:
    m, labels = ctx.frame("metrics"), ctx.frame("labels")
    ctx.sources["all rows"] = tables.shards_of(labels, ctx.spec()["evaluate"], [ctx.fit_shift])
    return tables.tab_layer_performance(m, ctx.layers(m), ctx.fit_shift, ctx.K, ctx.protocol(), shifts=ctx.shifts,
                                        cosines=ctx.offset_cosines())


def _layer_performance_heldout(ctx: Context) -> str:
    boot, labels = ctx.frame("bootstrap"), ctx.frame("labels")
    spec, b = ctx.spec("heldout"), ctx.cfg["bootstrap"]
    ctx.sources["all rows"] = tables.shards_of(labels, spec["evaluate"], [ctx.fit_shift])
    cap = (f"Held-out ranking on failed {tables.shift_label(ctx.shifts, ctx.fit_shift).lower()} "
           f"episodes: fit on collection {spec['fit']}, threshold calibration on {spec['calibrate']}, "
           f"evaluation on {spec['evaluate']} (disjoint resets and seeds; $K={ctx.K}$). Brackets: "
           f"{100 * b['level']:.0f}\\% episode-bootstrap intervals ({b['draws']} draws).")
    cap += tables.offset_note(ctx.offset_cosines(), ctx.layers(boot), ctx.fit_shift, ctx.shifts)
    return tables.tab_layer_performance(None, ctx.layers(boot), ctx.fit_shift, ctx.K, "heldout", boot=boot,
                                        label="tab:layer_performance_heldout", caption=cap, shifts=ctx.shifts)


def _transfer(ctx: Context) -> str:
    m, labels = ctx.frame("metrics"), ctx.frame("labels")
    others = list(ctx.cfg["evaluate"]["transfer_shifts"])
    for s in [ctx.fit_shift] + others:
        ctx.sources[tables.shift_label(ctx.shifts, s)] = tables.shards_of(labels, ctx.spec()["evaluate"], [s])
    return tables.tab_transfer(m, ctx.transfer_layer(ctx.layers(m)), ctx.fit_shift, others, ctx.K, ctx.shifts)


def _clean_warning(ctx: Context) -> str:
    m, labels = ctx.frame("metrics"), ctx.frame("labels")
    ctx.sources["all rows"] = tables.shards_of(labels, ctx.spec()["calibrate"], ["clean"])
    return tables.tab_clean_warning(ctx.frame("warnings"), ctx.layers(m), ctx.protocol())


def _warnings_writer(kind: str):
    def write(ctx: Context) -> str:
        m, labels = ctx.frame("metrics"), ctx.frame("labels")
        online = ctx.frame("online")
        ctx.sources["Baseline/Replay"] = tables.shards_of(labels, ctx.spec()["evaluate"], [ctx.fit_shift])
        for resp, paths in (ctx.cfg["warnings"].get("online_shards") or {}).items():
            ctx.sources[resp] = sorted(paths)
        return tables.tab_warnings(kind, m, ctx.frame("warnings"), ctx.layers(m), ctx.fit_shift, ctx.K,
                                   ctx.cfg["warnings"]["window_factor"], online, ctx.shifts)
    return write


def _k_sweep(ctx: Context) -> str:
    by_k, labels = ctx.by_k("metrics"), ctx.frame("labels")
    proto = ctx.protocol("sweep")
    ctx.sources["all rows"] = tables.shards_of(labels, ctx.spec("sweep")["evaluate"], [ctx.fit_shift])
    layers = ctx.layers(next(iter(by_k.values())))
    return tables.tab_k_sweep(by_k, ctx.transfer_layer(layers), ctx.fit_shift, proto, ctx.K, ctx.shifts)


def _layer_figure(ctx: Context) -> None:
    m = ctx.frame("metrics")
    layer_figure(m, ctx.layers(m), ctx.fit_shift, ctx.K, ctx.outputs)


METRICS = Input("metrics")
PAPER_LABELS = Input("labels")
WARNINGS_INPUTS = {"metrics": METRICS, "warnings": Input("warnings"), "online": Input("online"),
                   "labels": PAPER_LABELS}

register_output("tab_success", _success, {"labels": Input("labels", "all")}, keys=("labels.audit_file",))
register_output("tab_layer_performance", _layer_performance,
                {"metrics": METRICS, "labels": PAPER_LABELS, "monitors": Input("monitors")})
register_output("tab_transfer", _transfer, {"metrics": METRICS, "labels": PAPER_LABELS},
                keys=("paper.transfer_layer", "evaluate.transfer_shifts"))
register_output("tab_clean_warning", _clean_warning,
                {"metrics": METRICS, "warnings": Input("warnings"), "labels": PAPER_LABELS}, keys=("warnings",))
register_output("tab_layer_performance_heldout", _layer_performance_heldout,
                {"bootstrap": Input("bootstrap", "heldout"), "labels": Input("labels", "heldout"),
                 "monitors": Input("monitors", "heldout")},
                keys=("bootstrap",), when=lambda cfg: "heldout" in cfg["protocols"])
register_output("tab_k_sweep", _k_sweep,
                {"metrics": Input("metrics", "sweep", "sweep"), "labels": Input("labels", "sweep")},
                keys=("labels.k_sweep", "paper.transfer_layer"))
register_output("fig_layer_performance", _layer_figure, {"metrics": METRICS, "labels": PAPER_LABELS},
                exts=("pdf", "png"))


def build(name: str, inputs: Mapping[str, Sequence[str]], outputs_: Sequence[str], cfg: Mapping,
          shifts: Mapping[str, str] | None = None) -> dict:
    """Write paper output ``name`` to ``outputs_`` from ``inputs`` {input name: [paths]}; returns
    the row sources ({row label: [shard paths]})."""
    reg = outputs()
    if name not in reg:
        raise ValueError(f"paper: unknown output {name!r} (registered: {', '.join(reg)})")
    ctx = Context(name, cfg, inputs, [str(o) for o in outputs_], dict(shifts or {}))
    text = reg[name].writer(ctx)
    if text is not None:
        if "nan" in text.replace("\\nan", "").split():
            raise ValueError(f"paper: {name} would print nan")
        for o in ctx.outputs:
            Path(o).parent.mkdir(parents=True, exist_ok=True)
            Path(o).write_text(text)
    return ctx.sources
