"""The name lists of the project's registries, for the config schema (one name, one list).

The schema does not copy the names of shifts, monitors, responses or policy backends; it marks
those keys (``x-registry``, :func:`earlywarn.config.load_schema`) and the workflow validates the
config with :func:`names`, which reads the registries themselves. Like ``stages.py`` this module
sits above the house's layers (it imports the rollout half's shift registry and the policy
backends); nothing in ``traces/``, ``analysis/`` or ``paper/`` imports it.
"""
from __future__ import annotations

import importlib
import pkgutil
from pathlib import Path


def names() -> dict[str, list[str]]:
    """{list name: names}: ``shifts``, ``shifted`` (every shift but clean), ``monitors``,
    ``live_monitors`` (those with a warning table of their own, which run live), ``responses``
    and ``live_responses`` (all but none), ``backends``, ``placements``, ``sources`` (the trace
    source formats)."""
    from earlywarn.analysis.monitors import MONITORS
    from earlywarn.analysis.online import RESPONSES
    from earlywarn.collect.placement import PLACEMENTS
    from earlywarn.collect.shifts import SHIFTS
    from earlywarn.policies import BACKENDS
    from earlywarn.sources import SOURCES

    pkg = Path(importlib.import_module("earlywarn.policies").__file__).parent
    for info in pkgutil.iter_modules([str(pkg)]):
        if info.ispkg:
            importlib.import_module(f"earlywarn.policies.{info.name}")      # registers its backend
    return {"shifts": list(SHIFTS), "shifted": [s for s in SHIFTS if s != "clean"],
            "monitors": list(MONITORS), "live_monitors": [k for k, c in MONITORS.items() if c.warning_table],
            "responses": list(RESPONSES), "live_responses": [r for r in RESPONSES if r != "none"],
            "backends": list(BACKENDS), "placements": list(PLACEMENTS), "sources": list(SOURCES)}
