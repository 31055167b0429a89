"""Scripted privileged-state expert for LIBERO-10 tasks 0-4.

The expert reads the simulator (object poses, finger contacts, fixture joints) and returns
OSC_POSE delta actions ``(7,)``: 3 position + 3 axis-angle deltas in [-1, 1] (the controller
scales them by 0.05 m / 0.5 rad) and the gripper (+1 closes, -1 opens).

It is (almost) memoryless: every step it re-derives what to do from the state — which goal
predicate is still false, whether the target object is held, where the eef is — so it can
also relabel states the learned policy visits (DAgger) and it recovers from perturbations
(the demonstrations inject noise into executed actions).

Skills
------
``PickPlace(obj, dest)``   top-down grasp with a pose per object shape (cans: centre, boxes:
                           across the short side, mugs: rim opposite the handle, bowl: rim,
                           moka pot: body across the handle axis); carry at a safe height;
                           lower into / onto ``dest``; release.
``TurnKnob(stove)``        grasp the stove knob's bar and twist the wrist until the knob joint
                           is past the "on" threshold (task 2).
``CloseDrawer(cabinet)``   push the open bottom drawer's front face home (task 3).

Tasks (the BDDL goals of LIBERO-10 0-4) map to skill lists in :data:`TASK_PLANS`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional

import numpy as np

from earlywarn.geometry import rotvec_from_mat, rotz, wrap_pi

POS_GAIN = 10.0          # action = gain * error (m), saturating at 1 (= 0.05 m per step)
ROT_GAIN = 1.5           # action = gain * axis-angle error (rad), saturating at 1 (= 0.5 rad)
FINGER_CLEARANCE = 0.018 # lowest eef-site height above an object's bottom for a grasp
HELD_WIDTH = 0.036       # finger qpos below which touching pads count as a grasp
OPEN_WIDTH = 0.039       # finger joint qpos when fully open (each finger ~0.04)
OPENING_SPEED = 0.01     # finger_opening_speed (m/s) above which the fingers count as opening


#: gripper pointing down at yaw 0 (fingers then close along world x; LIBERO's start pose is yaw ~pi/2)
R_DOWN = np.diag([1.0, -1.0, -1.0])


#: yaw targets are chosen (mod pi) nearest the start yaw, so the wrist never turns > 90 deg
YAW_REF = np.pi / 2


def yaw_for_closing_axis(angle: float, current: float = 0.0) -> float:
    """Gripper yaw that makes the fingers close along the world direction ``angle``
    (rad, in the xy plane). With the eef frame ``Rz(yaw) @ R_DOWN`` the fingers close along
    the frame's local x, i.e. world ``Rz(yaw) @ (1, 0, 0)`` (measured from the finger bodies);
    the gripper is symmetric, so the yaw nearest ``current`` (mod pi) is returned."""
    yaw = angle
    k = np.round((current - yaw) / np.pi)
    return float(yaw + k * np.pi)


# --- object shape models ------------------------------------------------------------------
@dataclass
class Shape:
    """Local-frame geometry of a movable object, measured from its collision boxes."""
    kind: str                      # can | box | mug | bowl | moka
    lo: np.ndarray                 # (3,) local AABB of the main part
    hi: np.ndarray
    handle: Optional[np.ndarray] = None   # (3,) local centre of the handle (mug, moka)


def _kind(name: str) -> str:
    if "mug" in name:
        return "mug"
    if "bowl" in name:
        return "bowl"
    if "moka" in name:
        return "moka"
    if any(k in name for k in ("cream_cheese", "butter")):
        return "box"
    return "can"


def _geom_box_local(model, data, g, R_b, p_b):
    """8 corners of geom ``g`` in the frame (R_b, p_b) → (8, 3)."""
    R = data.geom_xmat[g].reshape(3, 3)
    p = data.geom_xpos[g]
    t = model.geom_type[g]
    s = model.geom_size[g]
    if t == 7:  # mesh
        mid = model.geom_dataid[g]
        a = model.mesh_vertadr[mid]
        v = model.mesh_vert[a:a + model.mesh_vertnum[mid]]
    else:
        ext = {6: s, 5: np.array([s[0], s[0], s[1]]), 2: np.array([s[0]] * 3)}.get(
            int(t), np.array([s[0], s[0], s[1] + s[0]]))
        v = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * ext
    w = v @ R.T + p
    return (w - p_b) @ R_b


def measure_shape(inner, name: str) -> Shape:
    """Shape of movable object ``name`` from the current sim state."""
    sim = inner.sim
    m, d = sim.model, sim.data
    bid = inner.obj_body_id[name]
    R_b = d.body_xmat[bid].reshape(3, 3)
    p_b = d.body_xpos[bid]
    kind = _kind(name)
    geoms = [m.geom_name2id(g) for g in inner.objects_dict[name].contact_geoms]
    pts = {g: _geom_box_local(m, d, g, R_b, p_b) for g in geoms}
    allp = np.concatenate(list(pts.values()))
    lo, hi = allp.min(0), allp.max(0)
    handle = None
    if kind == "mug":
        # the handle is the part outside the cup's circle: split on the geoms whose centre is
        # farthest from the centre of the others (LIBERO's mug boxes: g1..g3 are the handle)
        names = {g: m.geom_id2name(g) for g in geoms}
        hg = [g for g in geoms if names[g] and names[g].rsplit("_g", 1)[-1] in ("1", "2", "3")]
        cup = [g for g in geoms if g not in hg]
        cp = np.concatenate([pts[g] for g in cup])
        lo, hi = cp.min(0), cp.max(0)
        handle = np.concatenate([pts[g] for g in hg]).mean(0)
    elif kind == "moka":
        names = {g: m.geom_id2name(g) for g in geoms}
        num = {g: int(names[g].rsplit("_g", 1)[-1]) for g in geoms if names[g]}
        body = [g for g in geoms if 2 <= num.get(g, 0) <= 8]
        hg = [g for g in geoms if 11 <= num.get(g, 0) <= 15]
        bp = np.concatenate([pts[g] for g in body])
        lo, hi = bp.min(0), bp.max(0)
        handle = np.concatenate([pts[g] for g in hg]).mean(0)
    elif kind == "bowl":
        pass
    return Shape(kind, lo, hi, handle)


# --- skills -------------------------------------------------------------------------------
@dataclass
class Target:
    """What the low-level controller should do this step."""
    pos: np.ndarray
    yaw: float
    grip: float                    # +1 close, -1 open


class ScriptedExpert:
    """Privileged-state expert for one LIBERO-10 task (0-4).

    Parameters
    ----------
    inner : the robosuite problem env (``OffScreenRenderEnv.env`` / ``LiberoEnv.inner``),
        already reset to an init state.
    task_id : LIBERO-10 task index (0-4).

    Call :meth:`act` with the current observation dict every step; :meth:`reset` after every
    env reset (it re-measures object shapes).
    """

    def __init__(self, inner, task_id: int):
        if task_id not in TASK_PLANS:
            raise ValueError(f"expert: no scripted plan for libero_10 task {task_id} (have {sorted(TASK_PLANS)})")
        self.inner = inner
        self.task_id = int(task_id)
        self.plan = TASK_PLANS[task_id]
        self.reset()

    # -- state access --------------------------------------------------------------------
    def reset(self, inner=None) -> None:
        if inner is not None:
            self.inner = inner
        inner = self.inner
        self.shapes = {n: measure_shape(inner, n) for n in inner.objects_dict}
        m = inner.sim.model
        grip = inner.robots[0].gripper
        self._pads = [{m.geom_name2id(n) for n in grip.important_geoms[k]}
                      for k in ("left_fingerpad", "right_fingerpad")]
        self._finger_qpos = [m.get_joint_qpos_addr(j) for j in grip.joints]
        self._finger_qvel = [m.get_joint_qvel_addr(j) for j in grip.joints]
        self.phase = ""
        self._geom_cache: dict = {}

    @property
    def sim(self):
        return self.inner.sim

    def body_pose(self, body: str):
        if body in self.inner.obj_body_id:      # a movable object / fixture name
            return self.obj_pose(body)
        bid = self.sim.model.body_name2id(body)
        return (np.array(self.sim.data.body_xpos[bid]),
                np.array(self.sim.data.body_xmat[bid]).reshape(3, 3))

    def obj_pose(self, name: str):
        bid = self.inner.obj_body_id[name]
        return (np.array(self.sim.data.body_xpos[bid]),
                np.array(self.sim.data.body_xmat[bid]).reshape(3, 3))

    def eef(self):
        site = self.inner.robots[0].eef_site_id
        return (np.array(self.sim.data.site_xpos[site]),
                np.array(self.sim.data.site_xmat[site]).reshape(3, 3))

    def finger_width(self) -> float:
        q = self.sim.data.qpos
        return float(abs(q[self._finger_qpos[0]]) + abs(q[self._finger_qpos[1]])) / 2.0

    def finger_opening_speed(self) -> float:
        """d(finger_width)/dt in m/s: > 0 while the fingers open, < 0 while they close."""
        q, v = self.sim.data.qpos, self.sim.data.qvel
        return float(sum(np.sign(q[a]) * v[b] for a, b in zip(self._finger_qpos, self._finger_qvel))) / 2.0

    def touching(self, geom_ids: set) -> tuple[bool, bool]:
        """(left pad touches, right pad touches) any geom in ``geom_ids``."""
        d = self.sim.data
        left = right = False
        L, R = self._pads
        for i in range(d.ncon):
            c = d.contact[i]
            for a, b in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if b in geom_ids:
                    left |= a in L
                    right |= a in R
        return left, right

    def object_geoms(self, name: str) -> set:
        gs = self._geom_cache.get(name)
        if gs is None:
            m = self.sim.model
            gs = self._geom_cache[name] = {m.geom_name2id(g) for g in self.inner.objects_dict[name].contact_geoms}
        return gs

    def held(self, name: str) -> bool:
        """Both finger pads touch ``name`` and the fingers have closed on it (pads merely
        resting on an object with the gripper open do not count)."""
        l, r = self.touching(self.object_geoms(name))
        return l and r and self.finger_width() < HELD_WIDTH

    def pred(self, p) -> bool:
        return bool(self.inner._eval_predicate(list(p)))

    # -- control -------------------------------------------------------------------------
    def _action(self, t: Target) -> np.ndarray:
        pos, R = self.eef()
        a = np.zeros(7)
        a[:3] = np.clip(POS_GAIN * (t.pos - pos), -1.0, 1.0)
        R_d = rotz(t.yaw) @ R_DOWN
        a[3:6] = np.clip(ROT_GAIN * rotvec_from_mat(R_d @ R.T), -1.0, 1.0)
        a[6] = t.grip
        return a

    def current_yaw(self) -> float:
        _, R = self.eef()
        # yaw of the gripper's closing axis (local y maps to world Rz(yaw) @ (0, -1, 0))
        y = -R[:, 1]
        return float(np.arctan2(-y[0], y[1]))

    def act(self, obs: Optional[dict] = None) -> np.ndarray:
        """(7,) expert action for the current sim state."""
        for skill in self.plan:
            if not skill.done(self):
                t = skill.target(self)
                self.phase = f"{type(skill).__name__}:{skill.phase}"
                return self._action(t)
        self.phase = "done"
        pos, _ = self.eef()
        return self._action(Target(pos + np.array([0, 0, 0.02]), self.current_yaw(), -1.0))


class Skill:
    phase = ""

    def done(self, ex: ScriptedExpert) -> bool:
        raise NotImplementedError

    def target(self, ex: ScriptedExpert) -> Target:
        raise NotImplementedError


def _approach(ex: ScriptedExpert, grasp: np.ndarray, yaw: float, hover: float, skill: Skill,
              close_ok: bool = True, geoms: Optional[set] = None) -> Target:
    """Move above ``grasp``, align yaw, descend, close (shared by every grasping skill).

    ``geoms``: the grasped object's geoms. With them, fingers nearly shut on a thin part (a
    mug's rim closes them to ~4 mm) count as a miss only when no pad touches the object, and
    the gripper is (re)closed only while the fingers are not opening -- without
    this the labels blip open for one step right after a rim grasp and blip closed while a
    released object settles, and the cloned policy learns to chatter the gripper.
    """
    pos, _ = ex.eef()
    dxy = np.linalg.norm(pos[:2] - grasp[:2])
    dyaw = abs(wrap_pi(ex.current_yaw() - yaw))
    width = ex.finger_width()
    above = np.array([grasp[0], grasp[1], grasp[2] + hover])
    touch = any(ex.touching(geoms)) if geoms is not None else False
    if width < 0.004 and not touch:            # closed on nothing: open and rise
        skill.phase = "missed"
        return Target(np.array([pos[0], pos[1], max(pos[2], grasp[2] + hover)]), yaw, -1.0)
    if dxy > 0.02 or (dyaw > 0.15 and pos[2] > grasp[2] + 0.03):
        if pos[2] < grasp[2] + hover - 0.03 and dxy > 0.03:
            skill.phase = "rise"
            return Target(np.array([pos[0], pos[1], grasp[2] + hover]), yaw, -1.0)
        skill.phase = "move"
        return Target(above, yaw, -1.0)
    err = np.linalg.norm(pos - grasp)
    closing = geoms is None or ex.finger_opening_speed() <= OPENING_SPEED
    if closing and (err < 0.012 or (width < OPEN_WIDTH - 0.003 and err < 0.03 and close_ok)):
        skill.phase = "close"
        return Target(grasp, yaw, 1.0 if close_ok else -1.0)
    skill.phase = "descend"
    return Target(grasp, yaw, -1.0)


class PickPlace(Skill):
    """Place movable ``obj`` so that ``pred`` holds; ``dest`` names the body/site to go to.

    ``dest_kind``: ``body`` (object body xy) or ``site``; ``place_z``: height of the
    object's bottom at release (absolute, m); ``carry_z``: bottom height while carrying;
    ``offset``: (2,) xy offset of the placement from the destination centre.
    """

    def __init__(self, obj, pred, dest, dest_kind="body", place_z=None, carry_z=None,
                 offset=(0.0, 0.0), release_below=0.01):
        self.obj, self.pred, self.dest, self.dest_kind = obj, pred, dest, dest_kind
        self.place_z, self.carry_z = place_z, carry_z
        self.offset = np.array(offset, dtype=float)
        self.release_below = release_below

    def done(self, ex):
        return ex.pred(self.pred) and not ex.held(self.obj)

    # grasp pose per object shape: (world grasp point, closing-axis angle)
    def grasp_pose(self, ex):
        sh = ex.shapes[self.obj]
        p, R = ex.obj_pose(self.obj)
        lo, hi = sh.lo, sh.hi
        c = (lo + hi) / 2
        if sh.kind == "can":
            # close along the narrower horizontal extent (the soup can's collision box is
            # 6.2 x 7.7 cm: across y the open fingers (8 cm) barely clear it)
            g = np.array([c[0], c[1], hi[2] - 0.03])
            ext = hi - lo
            short = np.array([1.0, 0, 0]) if ext[0] < ext[1] else np.array([0, 1.0, 0])
            ax = R @ short
            return p + R @ g, float(np.arctan2(ax[1], ax[0]))
        if sh.kind == "box":
            g = np.array([c[0], c[1], c[2]])
            ext = hi - lo
            # flat boxes: the fingertips reach ~2 cm below the eef site and must clear the table
            g = p + R @ g
            g[2] = max(g[2], self.bottom(ex) + FINGER_CLEARANCE)
            short = np.array([1.0, 0, 0]) if ext[0] < ext[1] else np.array([0, 1.0, 0])
            ax = R @ short
            return g, float(np.arctan2(ax[1], ax[0]))
        if sh.kind == "moka":
            g = np.array([c[0], c[1], hi[2] - 0.035])
            hd = R @ (sh.handle - c)
            ang = np.arctan2(hd[1], hd[0]) + np.pi / 2     # close across the handle axis
            return p + R @ g, float(ang)
        if sh.kind in ("mug", "bowl"):
            r_out = 0.5 * min(hi[0] - lo[0], hi[1] - lo[1])
            cw = p + R @ np.array([c[0], c[1], 0.0])
            if sh.kind == "mug":
                hd = R @ (sh.handle - c)
                u = -hd[:2] / max(np.linalg.norm(hd[:2]), 1e-9)   # rim opposite the handle
                depth = 0.025
            else:
                u = np.array([0.0, -1.0])                        # rim side facing -y
                depth = 0.018
            gp = np.array([cw[0] + u[0] * (r_out - 0.008), cw[1] + u[1] * (r_out - 0.008),
                           (p + R @ hi)[2] - depth])
            return gp, float(np.arctan2(u[1], u[0]))
        raise ValueError(sh.kind)

    def bottom(self, ex) -> float:
        sh = ex.shapes[self.obj]
        p, R = ex.obj_pose(self.obj)
        corners = np.array([[x, y, z] for x in (sh.lo[0], sh.hi[0]) for y in (sh.lo[1], sh.hi[1])
                            for z in (sh.lo[2], sh.hi[2])])
        return float((p + corners @ R.T)[:, 2].min())

    def dest_xy(self, ex) -> np.ndarray:
        if self.dest_kind == "site":
            xy = np.array(ex.sim.data.get_site_xpos(self.dest))[:2]
        else:
            xy = ex.body_pose(self.dest)[0][:2]
        return xy + self.offset

    def target(self, ex):
        pos, _ = ex.eef()
        held = ex.held(self.obj)
        op, _ = ex.obj_pose(self.obj)
        if not held:
            if ex.pred(self.pred):                 # placed, still touching: open and rise
                self.phase = "release"
                return Target(pos + np.array([0, 0, 0.05]), ex.current_yaw(), -1.0)
            g, ang = self.grasp_pose(ex)
            yaw = ex.current_yaw() if ang is None else yaw_for_closing_axis(ang, YAW_REF)
            if ang is None:
                yaw = yaw_for_closing_axis(np.pi / 2, YAW_REF)
            return _approach(ex, g, yaw, 0.10, self, geoms=ex.object_geoms(self.obj))
        # held: lift, carry, lower, release
        yaw = ex.current_yaw()
        bot = self.bottom(ex)
        goal = self.dest_xy(ex)
        d = goal - op[:2]
        dist = np.linalg.norm(d)
        if ex.finger_opening_speed() > OPENING_SPEED and dist <= 0.03:   # a release has begun: finish it
            self.phase = "open"
            return Target(pos, yaw, -1.0)
        if dist > 0.015:
            if bot < self.carry_z - 0.02:
                self.phase = "lift"
                return Target(np.array([pos[0], pos[1], pos[2] + (self.carry_z - bot) + 0.01]), yaw, 1.0)
            self.phase = "carry"
            return Target(np.array([pos[0] + d[0], pos[1] + d[1], pos[2] + (self.carry_z - bot)]), yaw, 1.0)
        if bot > self.place_z + self.release_below:
            self.phase = "lower"
            return Target(np.array([pos[0] + d[0], pos[1] + d[1], pos[2] - (bot - self.place_z)]), yaw, 1.0)
        self.phase = "open"
        return Target(pos, yaw, -1.0)


class TurnKnob(Skill):
    """Grasp the stove knob's bar and twist it on (joint ``joint`` ≥ ``on_at`` rad)."""

    def __init__(self, stove="flat_stove_1", joint="flat_stove_1_button", on_at=0.9,
                 knob_geoms=("g19", "g20", "g21", "g22"), pred=("turnon", "flat_stove_1")):
        self.stove, self.joint, self.on_at, self.pred = stove, joint, on_at, list(pred)
        self.knob_geoms = knob_geoms

    def _q(self, ex):
        return float(ex.sim.data.qpos[ex.sim.model.get_joint_qpos_addr(self.joint)])

    def _geoms(self, ex):
        m = ex.sim.model
        return {m.geom_name2id(f"{self.stove}_{g}") for g in self.knob_geoms}

    def done(self, ex):
        pos, _ = ex.eef()
        if not ex.pred(self.pred):
            return False
        l, r = ex.touching(self._geoms(ex))
        return not (l or r) and self._q(ex) >= 0.5

    def target(self, ex):
        m = ex.sim.model
        bid = m.body_name2id(f"{self.stove}_button")
        jid = m.joint_name2id(self.joint)
        centre = np.array(ex.sim.data.xanchor[jid])
        gids = self._geoms(ex)
        top = max(ex.sim.data.geom_xpos[g][2] + m.geom_size[g][2] for g in gids)
        grasp = np.array([centre[0], centre[1], top - 0.012])
        R = np.array(ex.sim.data.body_xmat[bid]).reshape(3, 3)
        bar = np.arctan2(R[1, 0], R[0, 0])            # knob's local x: the bar's direction
        q = self._q(ex)
        pos, _ = ex.eef()
        l, r = ex.touching(gids)
        if q >= self.on_at or (q >= 0.5 and ex.pred(self.pred) and not (l and r)):
            self.phase = "release"
            return Target(np.array([pos[0], pos[1], max(pos[2], grasp[2] + 0.08)]) + np.array([0, 0, 0.03]),
                          ex.current_yaw(), -1.0)
        if l and r:
            self.phase = "twist"
            return Target(grasp, ex.current_yaw() + 0.35, 1.0)
        yaw = yaw_for_closing_axis(bar + np.pi / 2, YAW_REF)
        return _approach(ex, grasp, yaw, 0.08, self)


class CloseDrawer(Skill):
    """Push the drawer of joint ``joint`` closed (the BDDL ``close`` predicate)."""

    def __init__(self, joint="white_cabinet_1_bottom_level", body="white_cabinet_1_cabinet_bottom",
                 pred=("close", "white_cabinet_1_bottom_region"), push_z=0.95, front=-0.11):
        self.joint, self.body, self.pred = joint, body, list(pred)
        self.push_z, self.front = push_z, front

    def done(self, ex):
        return ex.pred(self.pred)

    def target(self, ex):
        bp, _ = ex.body_pose(self.body)
        pos, _ = ex.eef()
        yface = bp[1] + self.front                 # drawer front face (opens towards -y)
        start = np.array([bp[0], yface - 0.04, self.push_z])
        yaw = 0.0
        if pos[1] > yface + 0.005 and pos[2] < self.push_z + 0.06:
            # eef is over/inside the drawer (e.g. after placing the bowl): rise first
            self.phase = "clear"
            return Target(np.array([pos[0], pos[1] - 0.03, self.push_z + 0.12]), yaw, 1.0)
        if abs(pos[0] - start[0]) > 0.02 or pos[1] > yface - 0.015:
            if pos[2] < self.push_z + 0.06 and pos[1] > yface - 0.03:
                self.phase = "back"
                return Target(np.array([pos[0], yface - 0.05, pos[2] + 0.02]), yaw, 1.0)
            self.phase = "move"
            return Target(np.array([start[0], start[1], max(pos[2], self.push_z) if abs(pos[0] - start[0]) > 0.02 else self.push_z]), yaw, 1.0)
        if pos[2] > self.push_z + 0.01:
            self.phase = "descend"
            return Target(np.array([start[0], pos[1], self.push_z]), yaw, 1.0)
        self.phase = "push"
        return Target(np.array([start[0], yface + 0.06, self.push_z]), yaw, 1.0)


def _basket_plan(a, b):
    return [PickPlace(a, ["in", a, "basket_1_contain_region"], "basket_1", place_z=0.55, carry_z=0.66,
                      offset=(-0.03, 0.0)),
            PickPlace(b, ["in", b, "basket_1_contain_region"], "basket_1", place_z=0.55, carry_z=0.66,
                      offset=(0.035, 0.0))]


TASK_PLANS = {
    0: _basket_plan("alphabet_soup_1", "tomato_sauce_1"),
    1: _basket_plan("cream_cheese_1", "butter_1"),
    2: [TurnKnob(),
        PickPlace("moka_pot_1", ["on", "moka_pot_1", "flat_stove_1_cook_region"], "flat_stove_1_cook_region",
                  dest_kind="site", place_z=0.935, carry_z=1.0)],
    3: [PickPlace("akita_black_bowl_1", ["in", "akita_black_bowl_1", "white_cabinet_1_bottom_region"],
                  "white_cabinet_1_bottom_region", dest_kind="site", place_z=0.935, carry_z=1.0,
                  offset=(0.0, -0.045)),
        CloseDrawer()],
    4: [PickPlace("porcelain_mug_1", ["on", "porcelain_mug_1", "plate_1"], "plate_1", place_z=0.505, carry_z=0.56),
        PickPlace("white_yellow_mug_1", ["on", "white_yellow_mug_1", "plate_2"], "plate_2", place_z=0.505,
                  carry_z=0.56)],
}


# --- physics-only environment + measurement -----------------------------------------------
def make_physics_env(task_id: int, suite: str = "libero_10"):
    """(env, init_states, instruction) for a physics-only LIBERO env (no rendering)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    bm = benchmark.get_benchmark_dict()[suite]()
    task = bm.get_task(task_id)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    env = OffScreenRenderEnv(bddl_file_name=bddl, has_offscreen_renderer=False, use_camera_obs=False)
    return env, bm.get_task_init_states(task_id), task.language


WAIT_ACTION = np.array([0, 0, 0, 0, 0, 0, -1.0])


def run_expert_episode(env, init_state, task_id: int, max_steps: int = 520, seed: int = 0,
                       num_steps_wait: int = 10, noise: float = 0.0, rng=None, on_step=None) -> dict:
    """One expert episode on ``env`` (an ``OffScreenRenderEnv``) from ``init_state``.

    ``noise``: std of Gaussian noise added to the executed arm dims (labels stay clean);
    ``on_step(t, obs, label, executed)`` is called before each step. Returns
    ``{"success", "steps", "phase"}``."""
    env.seed(seed)
    env.reset()
    obs = env.set_init_state(init_state)
    for _ in range(num_steps_wait):
        obs, _, _, _ = env.step(WAIT_ACTION)
    ex = ScriptedExpert(env.env, task_id)
    rng = rng if rng is not None else np.random.default_rng(seed)
    success = False
    t = 0
    for t in range(max_steps):
        a = ex.act(obs)
        ex_a = a.copy()
        if noise > 0:
            ex_a[:6] = np.clip(ex_a[:6] + rng.normal(0, noise, 6), -1, 1)
        if on_step is not None:
            on_step(t, obs, a, ex_a)
        obs, _, done, _ = env.step(ex_a)
        if env.check_success():
            success = True
            break
    return {"success": success, "steps": t + 1, "phase": ex.phase}
