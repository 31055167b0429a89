"""Task progress from LIBERO's goal: one term per BDDL goal predicate, read from the real scene.

Every predicate of a task's goal (``env.task.goal``) becomes a **goal term** with three numbers
per control step, recorded in the trace's ``world.parquet`` (``g<i>_sat``, ``g<i>_dist``,
``g<i>_reach``):

- ``sat``: LIBERO's own check of the predicate (the success rule's);
- ``dist``: the continuous distance left to satisfy it: for ``On``/``In`` the distance from the
  object's body to its destination (the region's site, or the other object's body, as LIBERO's
  checks locate them), in metres; for ``Open``/``Close``/``TurnOn``/``TurnOff`` how far the
  articulated joint the predicate names is from the position where LIBERO's check flips (its
  ``default_*_ranges``), in radians for a hinge and metres for a slide; 0 once satisfied;
- ``reach``: the end effector's distance to what must move (the object; the joint's body: the
  knob, the drawer, the door), in metres.

What counts as progress and what a stall is (the ratchet over these terms) is the label stage's
business (:mod:`earlywarn.analysis.detectors`); this module only measures. Every predicate kind
of LIBERO-10's goals is covered (``on``, ``in``, ``open``, ``close``, ``turnon``, ``turnoff``);
any other is refused with a one-line :class:`GoalError` naming it.

:func:`goal_spec` describes the terms once per task (stored in the shard manifest's ``world``);
:func:`read_world` reads one step's row.
"""
from __future__ import annotations

import numpy as np

from earlywarn.traces.shard import pos_columns, term_column

#: binary predicates: the first argument moves to the second (a region site or an object)
PLACE_KINDS = ("on", "in")
#: unary predicates on an articulated joint: (LIBERO's range key, which end of it the check
#: compares with, the side of it the joint must be on, whether every joint must satisfy it)
JOINT_KINDS = {
    "open": ("default_open_ranges", max, "below", False),
    "close": ("default_close_ranges", min, "above", True),
    "turnon": ("default_turnon_ranges", min, "above", False),
    "turnoff": ("default_turnoff_ranges", max, "below", True),
}
KINDS = PLACE_KINDS + tuple(JOINT_KINDS)
#: MuJoCo joint types
_SLIDE, _HINGE = 2, 3


class GoalError(RuntimeError):
    """A goal predicate has no progress term (or names nothing the scene can measure)."""


def _articulation(inner, name: str):
    """(object owning the joints, joint names) of the articulated thing ``name`` a unary
    predicate names: a fixture/object (``flat_stove_1``) or a site of one
    (``white_cabinet_1_bottom_region``), as LIBERO's ``ObjectState``/``SiteObjectState`` find them."""
    state = inner.object_states_dict[name]
    if getattr(state, "object_state_type", "") == "site":
        return inner.get_object(state.parent_name), list(inner.object_sites_dict[name].joints)
    obj = inner.get_object(name)
    return obj, list(obj.joints)


def goal_spec(env, goal=None) -> dict:
    """The world spec of a :class:`~earlywarn.collect.env.LiberoEnv`'s task: ``objects`` (movable,
    in the scene's order), ``targets`` (the objects ``On``/``In`` place) and ``terms``, one per goal
    predicate: ``{"i", "pred", "kind", "object", "dest", "joints", "threshold", "side", "all",
    "unit"}`` (``dest`` for placements; the joint fields for articulated predicates). ``goal``:
    other predicates of the scene than its task's (tests)."""
    inner = env.inner
    model = inner.sim.model
    movable = list(env.task.objects)
    terms = []
    for i, pred in enumerate(env.task.goal if goal is None else goal):
        kind = str(pred[0]).lower()
        term = {"i": i, "pred": [str(p) for p in pred], "kind": kind}
        if kind in PLACE_KINDS:
            if len(pred) != 3 or pred[1] not in movable:
                raise GoalError(f"progress: goal predicate {pred} of task {env.task.task_id} does not place a movable "
                                 f"object (movable: {', '.join(movable)})")
            term.update(object=str(pred[1]), dest=str(pred[2]), unit="m")
        elif kind in JOINT_KINDS:
            if len(pred) != 2:
                raise GoalError(f"progress: goal predicate {pred} of task {env.task.task_id} should name one "
                                 f"articulated object")
            owner, joints = _articulation(inner, pred[1])
            key, end, side, every = JOINT_KINDS[kind]
            ranges = (owner.object_properties.get("articulation") or {}).get(key) or []
            if not joints or not ranges:
                raise GoalError(f"progress: goal predicate {pred} of task {env.task.task_id}: {pred[1]} has no "
                                 f"joint with {key}")
            types = {int(model.jnt_type[model.joint_name2id(j)]) for j in joints}
            if not types <= {_SLIDE, _HINGE}:
                raise GoalError(f"progress: goal predicate {pred}: joint types {sorted(types)} are neither slide nor hinge")
            term.update(object=str(pred[1]), joints=joints, threshold=float(end(ranges)), side=side, all=every,
                        unit="rad" if types == {_HINGE} else "m")
        else:
            raise GoalError(f"progress: goal predicate {pred} of task {env.task.task_id} has no progress term "
                             f"(supported kinds: {', '.join(KINDS)})")
        terms.append(term)
    return {"objects": movable, "targets": [t["object"] for t in terms if t["kind"] in PLACE_KINDS],
            "terms": terms}


class WorldReader:
    """Reads one world row per step from a LiberoEnv (ids looked up once per reset).

    ``spec`` is :func:`goal_spec` of the env's task."""

    def __init__(self, env, spec: dict):
        self.env, self.spec = env, spec
        self._ids = None
        self._has_joints = any("joints" in t for t in spec["terms"])

    def _lookup(self):
        inner = self.env.inner
        m = inner.sim.model
        ids = {}
        for term in self.spec["terms"]:
            if "joints" in term:
                jids = [m.joint_name2id(j) for j in term["joints"]]
                ids[term["i"]] = ([m.get_joint_qpos_addr(j) for j in term["joints"]], int(m.jnt_bodyid[jids[0]]))
        self._ids = (inner.sim, ids)
        return self._ids

    def _joint(self, term: dict, qpos, addrs):
        q = np.asarray([qpos[a] for a in addrs], dtype=np.float64)
        gap = np.maximum(0.0, term["threshold"] - q) if term["side"] == "above" else np.maximum(0.0, q - term["threshold"])
        return float(gap.sum() if term["all"] else gap.min())

    def read(self) -> dict:
        """One world row: :data:`earlywarn.traces.shard.WORLD_BASE`, every object's position and
        every goal term's sat/dist/reach."""
        env = self.env
        if self._has_joints:
            sim, ids = self._ids if self._ids is not None and self._ids[0] is env.inner.sim else self._lookup()
            qpos, xpos = sim.data.qpos, sim.data.body_xpos
        eef = env.eef_pos()
        pads = env.pad_contacts()
        pos = env.object_positions()
        row = {"eef_x": float(eef[0]), "eef_y": float(eef[1]), "eef_z": float(eef[2]),
               "finger": env.finger_width(),
               "grasp": ",".join(o for o in self.spec["objects"] if len(pads.get(o, ())) == 2),
               "touch": ",".join(o for o in self.spec["objects"] if pads.get(o))}
        for o in self.spec["objects"]:
            for c, v in zip(pos_columns(o), pos[o]):
                row[c] = float(v)
        for term in self.spec["terms"]:
            i = term["i"]
            sat = bool(env.eval_predicate(term["pred"]))
            if term["kind"] in PLACE_KINDS:
                p = pos[term["object"]]
                dist = float(np.linalg.norm(p - env.destination(term["dest"])))
                reach = float(np.linalg.norm(p - eef))
            else:
                addrs, body = ids[i]
                dist = self._joint(term, qpos, addrs)
                reach = float(np.linalg.norm(np.asarray(xpos[body]) - eef))
            row[term_column(i, "sat")] = sat
            row[term_column(i, "dist")] = 0.0 if sat else dist
            row[term_column(i, "reach")] = reach
        return row


def read_world(env, spec: dict) -> dict:
    """One world row of ``env`` now (a :class:`WorldReader` without the cached ids)."""
    return WorldReader(env, spec).read()
