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

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import pandas as pd

from earlywarn import pipeline
from earlywarn.analysis.monitors import MONITORS
from earlywarn.paper import tables
from earlywarn.paper.figures import layer_figure, score_traces_figure

#: config values that reach every paper output
SHARED_KEYS = ("labels.horizon_k", "labels.band_factor", "fit.shift", "capture.layers", "paper.layers",
               "paper.protocol", "collections", "protocols")


@dataclass(frozen=True)
class Input:
    """One intermediate input of a paper output.

    stage : ``events`` | ``labels`` | ``metrics`` | ``warnings`` | ``monitors`` | ``bootstrap`` | ``online`` |
        ``conformal`` | ``conformal_traces``.
    protocol : ``paper`` (``paper.protocol``), ``heldout``, ``sweep`` (heldout when configured,
        else the paper protocol), ``responses`` (``responses.protocol`` when online-response
        collections run, else the paper protocol) or, for events and labels, ``all`` (every collection).
    ks : ``main`` (``labels.horizon_k``) or ``sweep`` (every K of :func:`sweep_ks`).
    optional : left out (absent from ``ctx.inputs``) when the config has no such protocol.
    """

    stage: str
    protocol: str = "paper"
    ks: str = "main"
    optional: bool = False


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


def external_name(cfg: Mapping | None) -> str | None:
    """``paper.external.name`` of a study of imported collections (None for a rollout study)."""
    ext = ((cfg or {}).get("paper") or {}).get("external")
    return ext["name"] if ext else None


def outputs(cfg: Mapping | None = None) -> dict[str, PaperOutput]:
    """Every registered output in registration order, then one warnings table per monitor with
    ``warning_table``; with ``cfg``, only those whose ``when`` holds under it. A study of
    imported collections (``paper.external``) has its own outputs instead
    (:func:`external_outputs`)."""
    if external_name(cfg):
        return external_outputs(cfg)
    out = dict(OUTPUTS)
    for kind, cls in MONITORS.items():
        if cls.warning_table:
            name = f"tab_{kind}_warnings"
            out[name] = PaperOutput(name, _warnings_writer(kind), WARNINGS_INPUTS, ("warnings", "responses"),
                                    caption="tab_warnings.rst")
    return {n: o for n, o in out.items() if cfg is None or o.when(cfg)}


def resolve_protocol(sel: str, cfg: Mapping) -> str:
    """The protocol an :class:`Input` selector names under ``cfg``."""
    if sel == "paper":
        return cfg["paper"]["protocol"]
    if sel == "sweep":
        return "heldout" if "heldout" in cfg["protocols"] else cfg["paper"]["protocol"]
    if sel == "strength":        # the strength sweep's protocol
        return (cfg.get("strength_sweep") or {}).get("protocol", cfg["paper"]["protocol"])
    if sel == "responses":       # the online-response rollouts' own protocol (when they run)
        r = cfg.get("responses") or {}
        return r["protocol"] if r.get("collections") else cfg["paper"]["protocol"]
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
def _audit(ctx: Context, events: pd.DataFrame) -> dict:
    from earlywarn.analysis.audit import audit_figures

    return {"file": ctx.cfg["labels"].get("audit_file"), **audit_figures(events)}


def _success(ctx: Context) -> str:
    events = ctx.frame("events")
    return tables.tab_success(events, list(ctx.cfg["collections"]), ctx.sources, ctx.shifts, _audit(ctx, events),
                              ctx.cfg["collections"], _resample(ctx))


def _resample(ctx: Context) -> str:
    return str((ctx.cfg.get("shift") or {}).get("resample", "step"))


def _proto_shifts(ctx: Context, proto: str) -> dict:
    """The shift labels of ``proto``'s evaluation collection (persistent where it draws once per episode)."""
    col = ctx.cfg["collections"][ctx.cfg["protocols"][proto]["evaluate"]]
    return tables.persistent_shifts(ctx.shifts, col, _resample(ctx))


def _detector_settings(ctx: Context):
    from earlywarn.analysis.detectors import DetectorParams

    lab = ctx.cfg["labels"]
    return DetectorParams.from_config(lab.get("detectors")), lab.get("tau", "onset")


def _detectors(ctx: Context) -> str:
    params, tau = _detector_settings(ctx)
    return tables.tab_detectors(ctx.frame("events"), params, tau, ctx.sources, ctx.shifts,
                                ctx.cfg["labels"].get("audit_file"))


def _episodes(ctx: Context) -> str:
    return tables.episodes_csv(ctx.frame("events"), ctx.sources)


def _layer_performance(ctx: Context) -> str:
    m, labels = ctx.frame("metrics"), ctx.frame("labels")
    ctx.sources["all rows"] = tables.shards_of(labels, ctx.spec()["evaluate"], [ctx.fit_shift])
    return tables.tab_layer_performance(m, ctx.layers(m), ctx.fit_shift, ctx.K, ctx.protocol(), shifts=ctx.shifts,
                                        cosines=ctx.offset_cosines(), spec=ctx.spec())


def _layer_performance_heldout(ctx: Context) -> str:
    boot, labels = ctx.frame("bootstrap"), ctx.frame("labels")
    spec, b = ctx.spec("heldout"), ctx.cfg["bootstrap"]
    ctx.sources["all rows"] = tables.shards_of(labels, spec["evaluate"], [ctx.fit_shift])
    cap = (f"Held-out ranking on failed {tables.shift_label(ctx.shifts, ctx.fit_shift).lower()} "
           f"episodes ($K={ctx.K}$). {tables.split_note('heldout', spec)} "
           f"{tables.interval_note(b['level'], b['draws'], b['resample'])}")
    cap += tables.offset_note(ctx.offset_cosines(), ctx.layers(boot), ctx.fit_shift, ctx.shifts)
    return tables.tab_layer_performance(None, ctx.layers(boot), ctx.fit_shift, ctx.K, "heldout", boot=boot,
                                        label="tab:layer_performance_heldout", caption=cap, shifts=ctx.shifts)


def _transfer(ctx: Context) -> str:
    m, labels = ctx.frame("metrics"), ctx.frame("labels")
    others = list(ctx.cfg["evaluate"]["transfer_shifts"])
    spec = ctx.spec("sweep")
    for s in [ctx.fit_shift] + others:
        ctx.sources[tables.shift_label(ctx.shifts, s)] = tables.shards_of(labels, spec["evaluate"], [s])
    return tables.tab_transfer(m, ctx.transfer_layer(ctx.layers(m)), ctx.fit_shift, others, ctx.K, ctx.shifts,
                               evaluate=f"{spec['evaluate']} ({ctx.protocol('sweep').replace('_', '-')})",
                               protocol=ctx.protocol("sweep"), spec=spec)


def _clean_warning(ctx: Context) -> str:
    m, labels = ctx.frame("metrics"), ctx.frame("labels")
    ctx.sources["all rows"] = tables.shards_of(labels, ctx.spec()["calibrate"], ["clean"])
    online = ctx.frame("online")
    if len(online) and "shift" in online.columns:
        live = online[(online["response"] == "noop") & (online["shift"] == "clean")]
        if len(live):
            ctx.sources["No-op rows"] = sorted({p for ps in live["shards"] for p in ps})
    return tables.tab_clean_warning(ctx.frame("warnings"), ctx.layers(m), ctx.protocol(), online)


def _warnings_writer(kind: str):
    def write(ctx: Context) -> str:
        m, labels = ctx.frame("metrics"), ctx.frame("labels")
        online = ctx.frame("online")
        ctx.sources["Baseline/Replay"] = tables.shards_of(labels, ctx.spec()["evaluate"], [ctx.fit_shift])
        if len(online):
            for resp, g in online[online["monitor"] == kind].groupby("response"):
                ctx.sources[resp] = sorted({p for ps in g["shards"] for p in ps})
        r = ctx.cfg.get("responses") or {}
        live = (f"held out: live rollouts of their own scenes and seeds, the monitors of protocol "
                f"{r['protocol'].replace('_', '-')}" if r.get("collections") else "")
        return tables.tab_warnings(kind, m, ctx.frame("warnings"), ctx.layers(m), ctx.fit_shift, ctx.K,
                                   ctx.cfg["warnings"]["window_factor"], online, ctx.shifts, ctx.protocol(),
                                   ctx.spec(), live)
    return write


def _k_sweep(ctx: Context) -> str:
    by_k, labels = ctx.by_k("metrics"), ctx.frame("labels")
    proto = ctx.protocol("sweep")
    ctx.sources["all rows"] = tables.shards_of(labels, ctx.spec("sweep")["evaluate"], [ctx.fit_shift])
    layers = ctx.layers(next(iter(by_k.values())))
    return tables.tab_k_sweep(by_k, ctx.transfer_layer(layers), ctx.fit_shift, proto, ctx.K, ctx.shifts,
                              ctx.spec("sweep"))


def _baselines(ctx: Context) -> str:
    from earlywarn.analysis.monitors import baseline_layers

    boot, labels = ctx.frame("bootstrap"), ctx.frame("labels")
    spec, b = ctx.spec("heldout"), ctx.cfg["bootstrap"]
    ctx.sources["all rows"] = tables.shards_of(labels, spec["evaluate"], [ctx.fit_shift])
    layers = baseline_layers(ctx.cfg, ctx.layers(boot))
    running = [MONITORS[k].name for k in MONITORS if k == "safemlp" and
               (ctx.cfg.get("baselines") or {}).get("mlp", {}).get("running", "max") == "max"]
    return tables.tab_baselines(boot, layers, ctx.fit_shift, ctx.K, spec, b["level"], b["draws"], ctx.shifts,
                                running_max=running, resample=b["resample"])


def _paired(ctx: Context) -> str:
    p, labels = ctx.frame("paired"), ctx.frame("labels")
    spec, b = ctx.spec("heldout"), ctx.cfg["bootstrap"]
    ctx.sources["all rows"] = tables.shards_of(labels, spec["evaluate"], [ctx.fit_shift])
    return tables.tab_paired(p, ctx.fit_shift, ctx.K, spec, b["level"], b["draws"], b["resample"], ctx.shifts)


def _time_matched(ctx: Context) -> str:
    boot, labels = ctx.frame("bootstrap"), ctx.frame("labels")
    spec, b = ctx.spec("heldout"), ctx.cfg["bootstrap"]
    ctx.sources["all rows"] = tables.shards_of(labels, spec["evaluate"], [ctx.fit_shift])
    layer = ctx.transfer_layer(ctx.layers(boot))
    return tables.tab_time_matched(boot, layer, ctx.fit_shift, spec, b["level"], b["draws"], ctx.shifts,
                                   b["resample"])


def _time_matched_figure(ctx: Context) -> None:
    from earlywarn.paper.figures import time_matched_figure

    boot, labels = ctx.frame("bootstrap"), ctx.frame("labels")
    ctx.sources["all rows"] = tables.shards_of(labels, ctx.spec("heldout")["evaluate"], [ctx.fit_shift])
    layer = ctx.transfer_layer(ctx.layers(boot))
    time_matched_figure(boot, tables.time_matched_kinds(boot, layer), tables.shift_label(ctx.shifts, ctx.fit_shift).lower(),
                        ctx.outputs)


def _task_holdout(ctx: Context) -> str:
    m, labels = ctx.frame("metrics"), ctx.frame("labels")
    conf = ctx.frame("conformal") if ctx.inputs.get("conformal") else None
    spec = ctx.spec("task_holdout")
    ctx.sources["all rows"] = tables.shards_of(labels, spec["evaluate"], [ctx.fit_shift])
    layer = ctx.transfer_layer(ctx.layers(m))
    return tables.tab_task_holdout(m, conf, layer, ctx.fit_shift, spec, float(ctx.cfg["conformal"]["figure_alpha"]),
                                   ctx.shifts)


def _refit(ctx: Context) -> str:
    spec = ctx.spec("heldout")
    ctx.sources["all rows"] = tables.shards_of(ctx.frame("labels"), spec["evaluate"], [ctx.fit_shift])
    return tables.tab_refit(ctx.frame("refit"), ctx.frame("bootstrap"), ctx.fit_shift, spec,
                            ctx.cfg["bootstrap"]["level"], ctx.shifts)


def _sweep_shards(ctx: Context) -> list[str]:
    shards = set()
    for p in ctx.inputs.get("strength", []):
        side = Path(str(p) + ".prov.json")
        if side.is_file():
            import json
            shards.update(json.loads(side.read_text()).get("shards", []))
    return sorted(shards)


def _strength(ctx: Context) -> str:
    ctx.sources["all rows"] = _sweep_shards(ctx)
    sw = ctx.cfg["strength_sweep"]
    return tables.tab_strength(ctx.frame("strength"), sw["shift"], sw["protocol"], ctx.cfg["bootstrap"]["level"],
                               ctx.shifts)


def _strength_figure(ctx: Context) -> None:
    from earlywarn.paper.figures import strength_figure

    st = ctx.frame("strength")
    ctx.sources["all rows"] = _sweep_shards(ctx)
    strength_figure(st, tables.strength_columns(st), tables.shift_label(ctx.shifts, ctx.cfg["strength_sweep"]["shift"]).lower(),
                    ctx.outputs)


def _layer_figure(ctx: Context) -> None:
    m = ctx.frame("metrics")
    boot = None
    if ctx.inputs.get("bootstrap") and ctx.protocol() != "heldout":    # held-out points beside the paper's
        boot = ctx.frame("bootstrap")
        ctx.sources["held-out points"] = tables.shards_of(ctx.frame("heldout_labels"), ctx.spec("heldout")["evaluate"],
                                                          [ctx.fit_shift])
    ctx.sources["all rows"] = tables.shards_of(ctx.frame("labels"), ctx.spec()["evaluate"], [ctx.fit_shift])
    layer_figure(m, ctx.layers(m), ctx.fit_shift, ctx.K, ctx.outputs, boot=boot, protocol=ctx.protocol())


def _conformal(ctx: Context) -> str:
    conf, labels = ctx.frame("conformal"), ctx.frame("labels")
    spec = ctx.spec("heldout")
    ctx.sources["evaluation rows"] = tables.shards_of(labels, spec["evaluate"], [ctx.fit_shift, "clean"])
    ctx.sources["calibration rows"] = tables.shards_of(labels, spec["calibrate"], ["clean"])
    layer = ctx.transfer_layer(ctx.layers(conf))
    return tables.tab_conformal(conf, layer, ctx.fit_shift, ctx.K, spec, float(ctx.cfg["conformal"]["figure_alpha"]),
                                ctx.shifts)


def _score_traces(ctx: Context) -> None:
    from earlywarn.config import ConfigError

    tr, conf, labels = ctx.frame("traces"), ctx.frame("conformal"), ctx.frame("labels")
    c = ctx.cfg["conformal"]
    if len(tr) and c["monitor"] not in set(tr["monitor"]):       # (no traces: empty panels, no error)
        raise ConfigError(f"config: conformal.monitor = {c['monitor']!r} is not a fitted monitor "
                          f"(allowed values: {', '.join(k for k in MONITORS if k in set(tr['monitor']))})")
    layer = ctx.transfer_layer(ctx.layers(conf))
    ctx.sources["all rows"] = tables.shards_of(labels[labels["episode_id"].isin(set(tr["episode_id"]))],
                                               ctx.spec("heldout")["evaluate"])
    score_traces_figure(tr, c["monitor"], layer, c["figure_alpha"], ctx.K, ctx.outputs,
                        tables.shift_label(ctx.shifts, ctx.fit_shift).lower(), ctx.cfg["warnings"]["percentile"])


METRICS = Input("metrics")
PAPER_LABELS = Input("labels")
WARNINGS_INPUTS = {"metrics": METRICS, "warnings": Input("warnings"), "online": Input("online", "responses"),
                   "labels": PAPER_LABELS}

EVENTS_ALL = {"events": Input("events", "all")}
DETECTOR_KEYS = ("labels.audit_file",) + pipeline.DETECTOR_KEYS
register_output("tab_success", _success, EVENTS_ALL, keys=DETECTOR_KEYS + ("shift.resample",))
register_output("tab_detectors", _detectors, EVENTS_ALL, keys=DETECTOR_KEYS)
register_output("episodes", _episodes, EVENTS_ALL, keys=DETECTOR_KEYS, exts=("csv",))
register_output("tab_layer_performance", _layer_performance,
                {"metrics": METRICS, "labels": PAPER_LABELS, "monitors": Input("monitors")})
register_output("tab_transfer", _transfer, {"metrics": Input("metrics", "sweep"), "labels": Input("labels", "sweep")},
                keys=("paper.transfer_layer", "evaluate.transfer_shifts"))
register_output("tab_clean_warning", _clean_warning,
                {"metrics": METRICS, "warnings": Input("warnings"), "labels": PAPER_LABELS,
                 "online": Input("online", "responses")}, keys=("warnings", "responses"))
register_output("tab_layer_performance_heldout", _layer_performance_heldout,
                {"bootstrap": Input("bootstrap", "heldout"), "labels": Input("labels", "heldout"),
                 "monitors": Input("monitors", "heldout")},
                keys=("bootstrap",), when=lambda cfg: "heldout" in cfg["protocols"])
register_output("tab_k_sweep", _k_sweep,
                {"metrics": Input("metrics", "sweep", "sweep"), "labels": Input("labels", "sweep")},
                keys=("labels.k_sweep", "paper.transfer_layer"))
register_output("tab_baselines", _baselines,
                {"bootstrap": Input("bootstrap", "heldout"), "labels": Input("labels", "heldout")},
                keys=("bootstrap", "baselines.layers"), when=lambda cfg: "heldout" in cfg["protocols"])
register_output("tab_paired", _paired,
                {"paired": Input("paired", "heldout"), "labels": Input("labels", "heldout")},
                keys=("bootstrap",), when=lambda cfg: "heldout" in cfg["protocols"])
register_output("tab_time_matched", _time_matched,
                {"bootstrap": Input("bootstrap", "heldout"), "labels": Input("labels", "heldout")},
                keys=("bootstrap", "paper.transfer_layer"), when=lambda cfg: "heldout" in cfg["protocols"])
register_output("fig_time_matched", _time_matched_figure,
                {"bootstrap": Input("bootstrap", "heldout"), "labels": Input("labels", "heldout")},
                keys=("bootstrap", "paper.transfer_layer"), exts=("pdf", "png"),
                when=lambda cfg: "heldout" in cfg["protocols"])
register_output("tab_task_holdout", _task_holdout,
                {"metrics": Input("metrics", "task_holdout"), "labels": Input("labels", "task_holdout"),
                 "conformal": Input("conformal", "task_holdout")},
                keys=("paper.transfer_layer", "conformal.figure_alpha"),
                when=lambda cfg: "task_holdout" in cfg["protocols"])
register_output("tab_refit", _refit,
                {"refit": Input("refit", "heldout"), "bootstrap": Input("bootstrap", "heldout"),
                 "labels": Input("labels", "heldout")},
                keys=("bootstrap",), when=lambda cfg: "heldout" in cfg["protocols"] and cfg["bootstrap"]["refit"] > 0)
SWEEP = lambda cfg: bool((cfg.get("strength_sweep") or {}).get("collections"))      # noqa: E731
register_output("tab_strength", _strength, {"strength": Input("strength", "strength")},
                keys=("strength_sweep", "bootstrap"), when=SWEEP)
register_output("fig_strength", _strength_figure, {"strength": Input("strength", "strength")},
                keys=("strength_sweep", "bootstrap"), exts=("pdf", "png"), when=SWEEP)
register_output("fig_layer_performance", _layer_figure,
                {"metrics": METRICS, "labels": PAPER_LABELS,
                 "bootstrap": Input("bootstrap", "heldout", optional=True),
                 "heldout_labels": Input("labels", "heldout", optional=True)},
                keys=("bootstrap",), exts=("pdf", "png"))
HELDOUT = lambda cfg: "heldout" in cfg["protocols"]      # noqa: E731


def _added_value(ctx: Context) -> str:
    from earlywarn.paper.added import tab_added_value

    spec, b = ctx.spec("heldout"), ctx.cfg["bootstrap"]
    ctx.sources["all rows"] = tables.shards_of(ctx.frame("labels"), spec["evaluate"], [ctx.fit_shift])
    return tab_added_value(ctx.frame("added"), ctx.frame("added_paired"), ctx.fit_shift, spec, ctx.K, b["level"],
                           b["draws"], b["resample"], int(ctx.cfg["added_value"]["degree"]),
                           tables.shift_label(ctx.shifts, ctx.fit_shift).lower(),
                           bool(ctx.cfg["added_value"]["select_x"]))


def _aligned_figure(ctx: Context) -> None:
    from earlywarn.analysis.evaluate import monitor_columns
    from earlywarn.paper.figures import ALIGNED_CLOCKS, aligned_figure

    scores, labels = ctx.frame("scores"), ctx.frame("labels")
    ctx.sources["all rows"] = tables.shards_of(labels, ctx.spec("heldout")["evaluate"], [ctx.fit_shift])
    cols = monitor_columns(scores)
    deepest = max((l for k, l, _ in cols if l >= 0), default=-1)
    pick = [c for c in cols if c[0] in MONITORS and MONITORS[c[0]].role in ("activations", "learned")
            and c[1] == deepest] + [c for k in ALIGNED_CLOCKS for c in cols if c[0] == k]
    aligned_figure(scores, pick, tables.shift_label(ctx.shifts, ctx.fit_shift).lower(), ctx.outputs)


def _paired_figure(ctx: Context) -> None:
    from earlywarn.paper.figures import paired_forest

    ctx.sources["all rows"] = tables.shards_of(ctx.frame("labels"), ctx.spec("heldout")["evaluate"], [ctx.fit_shift])
    paired_forest(ctx.frame("paired"), ctx.fit_shift, tables.PAIRED_VARIANTS, ctx.outputs)


register_output("fig_aligned", _aligned_figure,
                {"scores": Input("scores", "heldout"), "labels": Input("labels", "heldout")},
                exts=("pdf", "png"), when=HELDOUT)
register_output("fig_paired", _paired_figure,
                {"paired": Input("paired", "heldout"), "labels": Input("labels", "heldout")},
                keys=("bootstrap",), exts=("pdf", "png"), when=HELDOUT)
register_output("tab_added_value", _added_value,
                {"added": Input("added", "heldout"), "added_paired": Input("added_paired", "heldout"),
                 "labels": Input("labels", "heldout")},
                keys=("bootstrap", "added_value"), when=HELDOUT)
# the conformal stage's own settings reach these through its sidecar; the keys here are those the
# writers read (conformal.monitor and figure_alpha reach only the figure, not the stage)
register_output("tab_conformal", _conformal,
                {"conformal": Input("conformal", "heldout"), "labels": Input("labels", "heldout")},
                keys=("conformal.alphas", "conformal.figure_alpha", "warnings.percentile", "warnings.window_factor",
                      "paper.transfer_layer"),
                when=HELDOUT)
register_output("fig_score_traces", _score_traces,
                {"traces": Input("conformal_traces", "heldout"), "conformal": Input("conformal", "heldout"),
                 "labels": Input("labels", "heldout")},
                keys=("conformal.monitor", "conformal.figure_alpha", "warnings.percentile", "paper.transfer_layer"),
                exts=("pdf", "png"), when=HELDOUT)


# ---- the pre-registration's protocols (paper_outputs/PREREGISTRATION.md): tab_prereg, the verdicts
# of H1-H4, and per protocol its headline tables (paired differences, time-matched, added value)
def _paired_of(proto: str):
    def write(ctx: Context) -> str:
        p, labels = ctx.frame("paired"), ctx.frame("labels")
        spec, b = ctx.spec(proto), ctx.cfg["bootstrap"]
        ctx.sources["all rows"] = tables.shards_of(labels, spec["evaluate"], [ctx.fit_shift])
        return tables.tab_paired(p, ctx.fit_shift, ctx.K, spec, b["level"], b["draws"], b["resample"],
                                 _proto_shifts(ctx, proto), label=f"tab:paired_{proto}")
    return write


def _time_matched_of(proto: str):
    def write(ctx: Context) -> str:
        boot, labels = ctx.frame("bootstrap"), ctx.frame("labels")
        spec, b = ctx.spec(proto), ctx.cfg["bootstrap"]
        ctx.sources["all rows"] = tables.shards_of(labels, spec["evaluate"], [ctx.fit_shift])
        layer = ctx.transfer_layer(ctx.layers(boot))
        return tables.tab_time_matched(boot, layer, ctx.fit_shift, spec, b["level"], b["draws"],
                                       _proto_shifts(ctx, proto), b["resample"], label=f"tab:time_matched_{proto}")
    return write


def _added_value_of(proto: str):
    def write(ctx: Context) -> str:
        from earlywarn.paper.added import tab_added_value

        spec, b = ctx.spec(proto), ctx.cfg["bootstrap"]
        ctx.sources["all rows"] = tables.shards_of(ctx.frame("labels"), spec["evaluate"], [ctx.fit_shift])
        return tab_added_value(ctx.frame("added"), ctx.frame("added_paired"), ctx.fit_shift, spec, ctx.K, b["level"],
                               b["draws"], b["resample"], int(ctx.cfg["added_value"]["degree"]),
                               tables.shift_label(_proto_shifts(ctx, proto), ctx.fit_shift).lower(),
                               bool(ctx.cfg["added_value"]["select_x"]), label=f"tab:added_value_{proto}")
    return write


def _prereg(ctx: Context) -> str:
    from earlywarn.paper.prereg import PROTOCOLS, tab_prereg

    b = ctx.cfg["bootstrap"]
    frames, specs = {}, {}
    for proto, _ in PROTOCOLS:
        if ctx.inputs.get(f"paired_{proto}"):
            frames[proto] = (ctx.frame(f"paired_{proto}"), ctx.frame(f"added_{proto}"))
            specs[proto] = ctx.spec(proto)
            labels = ctx.frame(f"labels_{proto}")
            ctx.sources[proto] = tables.shards_of(labels, specs[proto]["evaluate"], [ctx.fit_shift])
    return tab_prereg(frames, ctx.fit_shift, specs, b["level"], b["draws"], b["resample"],
                      tables.shift_label(ctx.shifts, ctx.fit_shift).lower())


def _prereg_protocols() -> tuple[str, ...]:
    from earlywarn.paper.prereg import PROTOCOLS

    return tuple(p for p, _ in PROTOCOLS)


for _proto in _prereg_protocols():
    _when = (lambda p: lambda cfg: p in cfg["protocols"])(_proto)
    register_output(f"tab_paired_{_proto}", _paired_of(_proto),
                    {"paired": Input("paired", _proto), "labels": Input("labels", _proto)},
                    keys=("bootstrap", "shift.resample"), caption="tab_paired.rst", when=_when)
    register_output(f"tab_time_matched_{_proto}", _time_matched_of(_proto),
                    {"bootstrap": Input("bootstrap", _proto), "labels": Input("labels", _proto)},
                    keys=("bootstrap", "paper.transfer_layer", "shift.resample"), caption="tab_time_matched.rst",
                    when=_when)
    register_output(f"tab_added_value_{_proto}", _added_value_of(_proto),
                    {"added": Input("added", _proto), "added_paired": Input("added_paired", _proto),
                     "labels": Input("labels", _proto)},
                    keys=("bootstrap", "added_value", "shift.resample"), caption="tab_added_value.rst", when=_when)
register_output("tab_prereg", _prereg,
                {k: v for p in _prereg_protocols() for k, v in
                 ((f"paired_{p}", Input("paired", p, optional=True)), (f"added_{p}", Input("added_paired", p, optional=True)),
                  (f"labels_{p}", Input("labels", p, optional=True)))},
                keys=("bootstrap",), when=lambda cfg: "prereg" in cfg["protocols"])


def _external_frames(ctx: Context, stage: str) -> dict:
    return {p: ctx.frame(f"{stage}_{p}") for p in ("seen", "unseen") if ctx.inputs.get(f"{stage}_{p}")}


def _external_table(ctx: Context) -> str:
    import json

    from earlywarn.paper.external import tab_external

    ext = ctx.cfg["paper"]["external"]
    labels = ctx.frame("labels")
    col = ctx.spec("seen")["evaluate"]
    ctx.sources["all rows"] = tables.shards_of(labels, col)
    splits = {p: json.loads(Path(ctx.inputs[f"splits_{p}"][0]).read_text()) for p in ("seen", "unseen")
              if ctx.inputs.get(f"splits_{p}")}
    events = ctx.frame("events")
    failure_times = bool(events.loc[~events["success"].astype(bool), "failure_t"].notna().any())
    return _external_writer(ctx, tab_external, splits, events, ext, failure_times)


def _external_writer(ctx, writer, splits, events, ext, failure_times) -> str:
    return writer(_external_frames(ctx, "bootstrap"), _external_frames(ctx, "paired"), _external_frames(ctx, "conformal"),
                  splits, events, ext["title"], float(ctx.cfg["conformal"]["figure_alpha"]), failure_times,
                  ext.get("published"), ext.get("tasks_note", ""), label=f"tab:external_{ext['name']}")


def _external_figure(ctx: Context) -> None:
    from earlywarn.paper.external import time_matched_external

    ctx.sources["all rows"] = tables.shards_of(ctx.frame("labels"), ctx.spec("seen")["evaluate"])
    time_matched_external(_external_frames(ctx, "bootstrap"), ctx.cfg["paper"]["external"]["title"], ctx.outputs)


def external_outputs(cfg: Mapping) -> dict[str, PaperOutput]:
    """The outputs of a study of imported collections (``paper.external.name`` = N):
    ``tab_external_N`` and ``fig_external_time_matched_N`` (:mod:`earlywarn.paper.external`),
    from the seen and unseen protocols it configures."""
    name = external_name(cfg)
    protos = [p for p in ("seen", "unseen") if p in cfg["protocols"]]
    ins = {"labels": Input("labels", protos[0] if protos else "seen"), "events": Input("events", "all")}
    for p in protos:
        ins.update({f"bootstrap_{p}": Input("bootstrap", p), f"paired_{p}": Input("paired", p),
                    f"conformal_{p}": Input("conformal", p), f"splits_{p}": Input("splits", p)})
    keys = ("bootstrap", "paper.external", "conformal.alphas", "conformal.figure_alpha")
    tab = PaperOutput(f"tab_external_{name}", _external_table, ins, keys, ("tex",), "tab_external.rst")
    fig = PaperOutput(f"fig_external_time_matched_{name}", _external_figure,
                      {k: v for k, v in ins.items() if k.startswith("bootstrap") or k == "labels"},
                      ("bootstrap", "paper.external"), ("pdf", "png"), "fig_external_time_matched.rst")
    return {o.name: o for o in (tab, fig)}


def build(name: str, inputs: Mapping[str, Sequence[str]], outputs_: Sequence[str], cfg: Mapping,
          shifts: Mapping[str, str] | None = None) -> dict:
    """Write paper output ``name`` to ``outputs_`` from ``inputs`` {input name: [paths]}; returns
    the row sources ({row label: [shard paths]})."""
    reg = outputs(cfg) if external_name(cfg) else outputs()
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
