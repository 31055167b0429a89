"""Scripted privileged-state expert for LIBERO-10 tasks 0-4.

The expert reads the simulator (object poses, collision geometry, finger contacts, fixture
joints) and returns OSC_POSE delta actions ``(7,)``: 3 position + 3 axis-angle deltas in
[-1, 1] (the controller scales them by 0.05 m / 0.5 rad) and the gripper (+1 closes, -1 opens).

It is memoryless: every step it re-derives what to do from the state — which goal predicate
is still false, whether the target object is held, where the eef is, which grasp and which
placement the current scene allows — so it can also relabel states the learned policy visits
(DAgger) and it recovers from perturbations (the demonstrations inject noise into executed
actions), including a missed grasp or a dropped object (it simply grasps again).

Geometry
--------
:class:`Scene` samples the collision geoms of every LIBERO object and fixture into surface
points (1 cm apart; mesh geoms by their vertices) once per reset and poses them with the
current sim state. The Panda gripper is modelled as boxes in the eef frame (two open fingers,
the hand, the wrist; measured from its collision geoms, :func:`gripper_boxes`). A candidate
pose is scored by its *clearance*: the smallest signed distance from the scene's points to
those boxes, swept along the approach (the vertical descent before a grasp, the carry-and-lower
path of a placement). Grasps and placements are chosen as the candidate with the largest
clearance (capped at :data:`CLEAR_CAP`, above which all count as free) minus a small preference
cost, so the fingers go where they fit between neighbours and walls.

Skills
------
``PickPlace(obj, pred, dest)``  grasp ``obj`` (candidates per object class from its geometry:
                           cans across their narrow side, flat boxes across the short side
                           anywhere along the long side, bowls at any point of the rim,
                           mugs at the rim away from the handle, the moka pot across its
                           body in whichever direction clears spout and handle), lift, carry
                           at a safe height, then either drop it into a container from just
                           above its rim (``release="drop"``: the basket) or lower it onto
                           the support (``release="lower"``: plate, stove, drawer floor) and
                           open. Misses and drops are re-grasped.
``TurnKnob(stove)``        grasp the knob's fin across its thickness (from the fin's geoms)
                           and twist the wrist until the knob joint is past "on" (task 2).
``CloseDrawer(cabinet)``   put the closed fingers against the middle of the drawer's front
                           (from the drawer's geoms) and push along the joint axis until the
                           BDDL ``close`` predicate holds (task 3).

Tasks (the BDDL goals of LIBERO-10 0-4, 6 and 7) map to skill lists in :data:`TASK_PLANS`; a region
of the table itself (task 6: right of the plate) is a destination with no movable owner.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from earlywarn.geometry import rotvec_from_mat, rotz, wrap_pi

POS_GAIN = 10.0          # action = gain * error (m), saturating at 1 (= 0.05 m per step)
ROT_GAIN = 1.5           # action = gain * axis-angle error (rad), saturating at 1 (= 0.5 rad)
HELD_WIDTH = 0.036       # finger qpos below which touching pads count as a grasp
OPEN_WIDTH = 0.039       # finger joint qpos when fully open (each finger ~0.04)
OPENING_SPEED = 0.01     # finger_opening_speed (m/s) above which the fingers count as opening
FINGERTIP = 0.010        # the finger meshes reach this far below the eef site
TABLE_GAP = 0.002        # fingertip height above the surface a low object stands on
HOVER = 0.10             # a grasp is approached vertically from at least this far above
MAX_HOVER = 0.16         # ... and from at most this far (the arm's reach; taller neighbours
                         # only matter if they are in the descent corridor, which is checked)
CLEAR_CAP = 0.015        # clearance (m) above which a candidate pose counts as free
POINT_SPACING = 0.01     # spacing of the surface points sampled on collision geoms (m)
SUPPORT_RADIUS = 0.02    # a placement's support: the destination's points this close (xy)

#: gripper pointing down at yaw 0 (fingers then close along world x; LIBERO's start pose is yaw ~pi/2)
R_DOWN = np.diag([1.0, -1.0, -1.0])

#: yaw targets are chosen (mod pi) nearest the start yaw, so the wrist never turns > 90 deg
YAW_REF = np.pi / 2

# Panda gripper in the eef frame (x: closing axis, y: finger width, z: towards the fingertips,
# i.e. world down when the gripper points down), from its collision geoms (fingers open):
FINGER_THICK = 0.026                       # finger mesh beyond its inner face, along x
FINGER_HALF_Y = 0.011
FINGER_Z = (-0.045, FINGERTIP)
HAND_BOX = ((-0.105, -0.034, -0.125), (0.105, 0.034, -0.030))
WRIST_BOX = ((-0.05, -0.05, -0.26), (0.05, 0.05, -0.125))   # link 7 and the flange, roughly


def yaw_for_closing_axis(angle: float, current: float = 0.0) -> float:
    """Gripper yaw that makes the fingers close along the world direction ``angle``
    (rad, in the xy plane). With the eef frame ``Rz(yaw) @ R_DOWN`` the fingers close along
    the frame's local x, i.e. world ``Rz(yaw) @ (1, 0, 0)`` (measured from the finger bodies);
    the gripper is symmetric, so the yaw nearest ``current`` (mod pi) is returned."""
    yaw = angle
    k = np.round((current - yaw) / np.pi)
    return float(yaw + k * np.pi)


#: gripper yaws the Panda's wrist reaches comfortably from LIBERO's start pose (yaw pi/2 with
#: joint 7 at ~0.8 rad; joint 7 ~ 2.4 - yaw, limits +-2.9): joint 7 stays within [-1.4, 2.3]
YAW_RANGE = (0.1, np.pi + 0.6)


def closing_yaw(angle: float, current: float, ref: float = YAW_REF) -> float:
    """Yaw that closes the fingers along world direction ``angle``: of the equivalent yaws
    (mod pi) inside :data:`YAW_RANGE` shifted by ``ref - YAW_REF``, the one nearest the
    ``current`` yaw -- so the wrist never turns by ~pi (a rotation whose axis is ill-defined,
    which tilts the gripper) nor winds towards its joint limits."""
    base = yaw_for_closing_axis(angle, ref)
    lo, hi = YAW_RANGE[0] + ref - YAW_REF, YAW_RANGE[1] + ref - YAW_REF
    opts = [y for y in (base - np.pi, base, base + np.pi) if lo <= y <= hi] or [base]
    return float(min(opts, key=lambda y: abs(wrap_pi(y - current))))


def eef_frame(yaw: float) -> np.ndarray:
    """(3, 3) orientation of the downward-pointing gripper at ``yaw``."""
    return rotz(yaw) @ R_DOWN


# --- geometry: gripper boxes, scene points, clearance ---------------------------------------
def gripper_boxes(width: float = OPEN_WIDTH, sweep: float = 0.0, fingers: bool = True) -> np.ndarray:
    """Boxes ``(k, 2, 3)`` (lo, hi corners) of the gripper in the eef frame: two fingers
    whose inner faces are ``width`` from the centre, the hand, the wrist. ``sweep`` (m)
    extends every box that far towards the hand (-z, world up when pointing down): the volume
    swept by a vertical approach from ``sweep`` above the pose."""
    zl, zh = FINGER_Z
    boxes = [[HAND_BOX[0], HAND_BOX[1]], [WRIST_BOX[0], WRIST_BOX[1]]]
    if fingers:
        boxes += [[(width, -FINGER_HALF_Y, zl), (width + FINGER_THICK, FINGER_HALF_Y, zh)],
                  [(-width - FINGER_THICK, -FINGER_HALF_Y, zl), (-width, FINGER_HALF_Y, zh)]]
    b = np.array(boxes, dtype=float)
    b[:, 0, 2] -= sweep
    return b


def box_sdf(q: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Signed distance ``(n,)`` from points ``q`` ``(n, 3)`` to the union of axis-aligned
    ``boxes`` ``(k, 2, 3)`` (negative inside)."""
    c = boxes.mean(1)
    h = (boxes[:, 1] - boxes[:, 0]) / 2.0
    d = np.abs(q[:, None, :] - c[None]) - h[None]
    out = np.linalg.norm(np.maximum(d, 0.0), axis=2)
    return (out + np.minimum(d.max(2), 0.0)).min(1)


def _box_surface(h: np.ndarray, spacing: float) -> np.ndarray:
    axes = [np.linspace(-a, a, max(2, int(np.ceil(2 * a / spacing)) + 1)) for a in h]
    pts = []
    for k in range(3):
        i, j = [a for a in range(3) if a != k]
        A, B = np.meshgrid(axes[i], axes[j], indexing="ij")
        for sgn in (-1.0, 1.0):
            P = np.zeros((A.size, 3))
            P[:, i], P[:, j], P[:, k] = A.ravel(), B.ravel(), sgn * h[k]
            pts.append(P)
    return np.concatenate(pts)


def geom_points(model, g: int, spacing: float = POINT_SPACING) -> np.ndarray:
    """Surface points ``(n, 3)`` of collision geom ``g`` in the geom's frame (boxes and
    cylinders on a ``spacing`` grid, meshes by their vertices; planes give none)."""
    t, s = int(model.geom_type[g]), np.asarray(model.geom_size[g], dtype=float)
    if t == 7:                                   # mesh
        mid = model.geom_dataid[g]
        a = model.mesh_vertadr[mid]
        v = np.asarray(model.mesh_vert[a:a + model.mesh_vertnum[mid]], dtype=float)
        return v[:: max(1, len(v) // 600)]
    if t == 6:                                   # box
        return _box_surface(s, spacing)
    if t in (2, 4):                              # sphere / ellipsoid
        n = max(12, int(4 * np.pi * s[0] ** 2 / spacing ** 2))
        i = np.arange(n) + 0.5
        phi, th = np.arccos(1 - 2 * i / n), np.pi * (1 + 5 ** 0.5) * i
        u = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
        return u * (s[:3] if t == 4 else s[0])
    if t in (3, 5):                              # capsule / cylinder (capsule as a taller cylinder)
        r, hz = s[0], s[1] + (s[0] if t == 3 else 0.0)
        ang = np.linspace(0, 2 * np.pi, max(8, int(2 * np.pi * r / spacing)), endpoint=False)
        zs = np.linspace(-hz, hz, max(2, int(np.ceil(2 * hz / spacing)) + 1))
        ring = np.stack([np.cos(ang) * r, np.sin(ang) * r], 1)
        side = np.array([[x, y, z] for z in zs for x, y in ring])
        caps = np.array([[x * f, y * f, z] for z in (-hz, hz) for f in (0.0, 0.5) for x, y in ring])
        return np.concatenate([side, caps])
    return np.zeros((0, 3))


class Scene:
    """The collision geoms of every LIBERO object and fixture of ``inner`` as surface points,
    posed with the current sim state (robot, table and floor are not part of it)."""

    def __init__(self, inner, spacing: float = POINT_SPACING):
        m = inner.sim.model
        owners = {**inner.objects_dict, **getattr(inner, "fixtures_dict", {})}
        root = {}
        for name, obj in owners.items():
            root[m.body_name2id(obj.root_body)] = name
        self.names = list(owners)
        idx = {n: i for i, n in enumerate(self.names)}
        geom_of, local, owner = [], [], []
        self.owner_geoms: dict = {n: set() for n in self.names}
        for g in range(m.ngeom):
            if not (m.geom_contype[g] or m.geom_conaffinity[g]):
                continue
            name = root.get(int(m.body_rootid[m.geom_bodyid[g]]))
            if name is None:
                continue
            self.owner_geoms[name].add(g)
            p = geom_points(m, g, spacing)
            if len(p):
                local.append(p)
                geom_of.append(np.full(len(p), g))
                owner.append(np.full(len(p), idx[name]))
        self.local = np.concatenate(local)
        self.geom_of = np.concatenate(geom_of)
        self.owner = np.concatenate(owner)
        self._key = None
        self._world = None

    def world(self, sim) -> np.ndarray:
        """All points ``(n, 3)`` in world coordinates, posed with the current sim state."""
        key = (float(sim.data.time), sim.data.qpos.tobytes())
        if key != self._key:
            R = np.asarray(sim.data.geom_xmat)[self.geom_of].reshape(-1, 3, 3)
            self._world = np.einsum("nij,nj->ni", R, self.local) + np.asarray(sim.data.geom_xpos)[self.geom_of]
            self._key = key
        return self._world

    def mask(self, of: Sequence[str] = (), without: Sequence[str] = ()) -> np.ndarray:
        """Boolean mask of the points owned by ``of`` (all if empty), minus ``without``."""
        ids = [self.names.index(n) for n in of if n is not None]     # None: a table region's owner
        m = np.isin(self.owner, ids) if of else np.ones(len(self.owner), bool)
        if without:
            m &= ~np.isin(self.owner, [self.names.index(n) for n in without if n is not None])
        return m

    def points(self, sim, of: Sequence[str] = (), without: Sequence[str] = ()) -> np.ndarray:
        return self.world(sim)[self.mask(of, without)]

    def geom_points(self, sim, geoms: set) -> np.ndarray:
        return self.world(sim)[np.isin(self.geom_of, sorted(geoms))]


def clearance(P: np.ndarray, pos: np.ndarray, R: np.ndarray, boxes: np.ndarray) -> float:
    """Smallest signed distance from world points ``P`` to ``boxes`` (eef frame) with the
    eef at ``pos`` with orientation ``R`` (+inf without points)."""
    if len(P) == 0:
        return float("inf")
    return float(box_sdf((P - pos) @ R, boxes).min())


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
    if any(k in name for k in ("cream_cheese", "butter", "chocolate_pudding")):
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
    return Shape(kind, lo, hi, handle)


# --- skills -------------------------------------------------------------------------------
@dataclass
class Target:
    """What the low-level controller should do this step."""
    pos: np.ndarray
    yaw: float
    grip: float                    # +1 close, -1 open
    R: Optional[np.ndarray] = None  # full orientation (overrides yaw), e.g. a pitched push


@dataclass
class Grasp:
    """One grasp candidate: eef position, closing-axis angle (world, rad), the yaw that
    realises it, a preference cost (m of clearance) and the score it got."""
    pos: np.ndarray
    angle: float
    yaw: float
    pref: float = 0.0
    hover: float = HOVER
    score: float = -np.inf
    clear: float = -np.inf         # clearance of the swept gripper (m, capped at CLEAR_CAP)


class ScriptedExpert:
    """Privileged-state expert for one LIBERO-10 task (0-4).

    Parameters
    ----------
    inner : the robosuite problem env (``OffScreenRenderEnv.env`` / ``LiberoEnv.inner``),
        already reset to an init state.
    task_id : LIBERO-10 task index (0-4).

    Call :meth:`act` with the current observation dict every step; :meth:`reset` after every
    env reset (it re-measures object shapes and re-samples the scene's geometry).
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
        self.scene = Scene(inner)
        m = inner.sim.model
        grip = inner.robots[0].gripper
        self._pads = [{m.geom_name2id(n) for n in grip.important_geoms[k]}
                      for k in ("left_fingerpad", "right_fingerpad")]
        self._fingers = [{m.geom_name2id(n) for n in grip.important_geoms[k]}
                         for k in ("left_finger", "right_finger")]
        self._finger_qpos = [m.get_joint_qpos_addr(j) for j in grip.joints]
        self._finger_qvel = [m.get_joint_qvel_addr(j) for j in grip.joints]
        self.phase = ""
        self._cache: dict = {}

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

    def touching(self, geom_ids: set, pads_only: bool = True) -> tuple[bool, bool]:
        """(left pad touches, right pad touches) any geom in ``geom_ids``; with
        ``pads_only=False`` any part of each finger counts."""
        d = self.sim.data
        left = right = False
        L, R = self._pads if pads_only else self._fingers
        for i in range(d.ncon):
            c = d.contact[i]
            for a, b in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if b in geom_ids:
                    left |= a in L
                    right |= a in R
        return left, right

    def in_contact(self, geoms_a: set, geoms_b: set) -> bool:
        """Whether any geom of ``geoms_a`` touches any geom of ``geoms_b``."""
        d = self.sim.data
        for i in range(d.ncon):
            c = d.contact[i]
            if (c.geom1 in geoms_a and c.geom2 in geoms_b) or (c.geom2 in geoms_a and c.geom1 in geoms_b):
                return True
        return False

    def object_geoms(self, name: str) -> set:
        return self.scene.owner_geoms[name]

    def held(self, name: str) -> bool:
        """Both finger pads touch ``name`` and the fingers have closed on it (pads merely
        resting on an object with the gripper open do not count)."""
        l, r = self.touching(self.object_geoms(name))
        return l and r and self.finger_width() < HELD_WIDTH

    def pred(self, p) -> bool:
        return bool(self.inner._eval_predicate(list(p)))

    def cached(self, key, fn):
        """``fn()`` memoised on ``key`` (a function of the rounded scene state, so the result
        stays a function of the state; the cache only saves recomputation)."""
        if key not in self._cache:
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = fn()
        return self._cache[key]

    def scene_key(self, without: Sequence[str] = (), res: float = 0.004) -> bytes:
        """The scene's geom poses (positions to ``res`` m, orientations to 0.05), without the
        objects ``without``: a cache key that changes when anything moves, drawers and knobs
        included."""
        gs = sorted(g for n, s in self.scene.owner_geoms.items() if n not in without for g in s)
        d = self.sim.data
        return (np.round(np.asarray(d.geom_xpos)[gs] / res).astype(np.int32).tobytes()
                + np.round(np.asarray(d.geom_xmat)[gs] / 0.05).astype(np.int8).tobytes())

    # -- control -------------------------------------------------------------------------
    def _action(self, t: Target) -> np.ndarray:
        pos, R = self.eef()
        a = np.zeros(7)
        a[:3] = np.clip(POS_GAIN * (t.pos - pos), -1.0, 1.0)
        R_d = t.R if t.R is not None else eef_frame(t.yaw)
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
    A miss (fingers shut on nothing) opens the gripper and rises; the next steps approach
    again, i.e. a missed grasp is re-grasped from the object's new pose.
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


def _horizontal_axes(R: np.ndarray) -> tuple[int, int, int]:
    """Indices (h1, h2, up) of the object's local axes: the two most horizontal, then the
    most vertical one (objects may lie on any side)."""
    up = int(np.argmax(np.abs(R[2])))
    h = [i for i in range(3) if i != up]
    return h[0], h[1], up


def _angle(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def _layer_boxes(q: np.ndarray, n: int = 4) -> np.ndarray:
    """Boxes ``(n, 2, 3)``: the eef-frame AABBs of ``n`` height layers of a held object's
    points ``q`` (eef frame, +z = world down), ordered top to bottom -- a bowl's narrow foot
    and wide rim get their own widths."""
    edges = np.linspace(q[:, 2].min(), q[:, 2].max() + 1e-9, n + 1)
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        m = (q[:, 2] >= a) & (q[:, 2] <= b)
        if m.any():
            lo, hi = q[m].min(0), q[m].max(0)
            out.append([[lo[0], lo[1], a], [hi[0], hi[1], b]])
    return np.array(out, dtype=float)


class PickPlace(Skill):
    """Place movable ``obj`` so that the BDDL predicate ``pred`` holds.

    Parameters
    ----------
    dest : the region site (``dest_kind="site"``) or the object (``dest_kind="body"``) that
        ``pred`` names; its owner (the site's parent object) is the support / container.
    release : ``"drop"``: release with the object's bottom ``drop_gap`` above the top of the
        destination's owner (a container's rim), so the fingers never enter it; ``"lower"``:
        lower onto the support (the highest point of the destination under the object's
        footprint, or ``place_z``) and open ``release_below`` above it or on touch-down.
    carry_z : lowest height (m, absolute) of the object's bottom while carrying.
    offset : (2,) preferred xy offset of the placement from the destination's centre.
    radius : ``body`` destinations: candidates within this xy distance of its centre (the
        BDDL ``on`` an object needs the centres within 3 cm: default 0, the centre only).
    grasp_dirs : preferred world closing-axis angles (rad) of a rim grasp (bowls).

    The placement xy is the candidate (a grid over the destination) whose path -- the
    object and the gripper lowered from the carry height, and for a drop the object's fall
    -- has the largest clearance from the scene.
    """

    def __init__(self, obj, pred, dest, dest_kind="site", release="lower", carry_z=None,
                 place_z=None, offset=(0.0, 0.0), radius=0.0, drop_gap=0.02, release_below=0.01,
                 grasp_dirs=None):
        if release not in ("drop", "lower"):
            raise ValueError(f"expert: PickPlace release must be 'drop' or 'lower', got {release!r}")
        self.obj, self.pred, self.dest, self.dest_kind = obj, list(pred), dest, dest_kind
        self.release, self.carry_z, self.place_z = release, carry_z, place_z
        self.offset = np.array(offset, dtype=float)
        self.radius, self.drop_gap, self.release_below = radius, drop_gap, release_below
        self.grasp_dirs = grasp_dirs

    def done(self, ex):
        """``pred`` holds and the fingers have let go (no finger touches the object)."""
        return ex.pred(self.pred) and not any(ex.touching(ex.object_geoms(self.obj), pads_only=False))

    # -- grasp -------------------------------------------------------------------------------
    def grasp_candidates(self, ex) -> list:
        """Grasp candidates for the object's class, from its geometry (world frame)."""
        sh = ex.shapes[self.obj]
        p, R = ex.obj_pose(self.obj)
        P = ex.scene.points(ex.sim, of=[self.obj])
        top, bottom = float(P[:, 2].max()), float(P[:, 2].min())
        lo, hi = sh.lo, sh.hi
        c = (lo + hi) / 2
        cw = p + R @ c
        out = []

        def add(pos, angle, pref=0.0):
            out.append(Grasp(np.asarray(pos, float), float(angle), yaw_for_closing_axis(angle, YAW_REF), pref))

        if sh.kind in ("can", "box"):
            i, j, _ = _horizontal_axes(R)
            ext = hi - lo
            short, long_ = (i, j) if ext[i] < ext[j] else (j, i)
            a0 = _angle(R[:, short])
            if sh.kind == "can":
                # close across the narrow side (the soup can's boxes are 6.2 x 7.7 cm: across
                # the wide side the open fingers barely clear it); nearby angles if blocked
                gz = top - 0.035
                for k, da in enumerate((0.0, np.pi / 6, -np.pi / 6, np.pi / 3, -np.pi / 3, np.pi / 2)):
                    add((cw[0], cw[1], gz), a0 + da, 0.003 * abs(da) / (np.pi / 6))
            else:
                # flat box: across the short side, anywhere along the long side (slides away
                # from a neighbour), the fingertips just above the table
                gz = max(cw[2], bottom + FINGERTIP + TABLE_GAP)
                hl = ext[long_] / 2 - 0.012
                L = R[:, long_]
                for s in np.linspace(-hl, hl, 7):
                    add((cw[0] + s * L[0], cw[1] + s * L[1], gz), a0, 0.1 * abs(s))
        elif sh.kind in ("mug", "bowl"):
            r_out = 0.5 * min(hi[0] - lo[0], hi[1] - lo[1])
            cw = p + R @ np.array([c[0], c[1], 0.0])
            rim_top = (p + R @ hi)[2]
            if sh.kind == "mug":
                hd = R @ (sh.handle - c)
                phi0 = _angle(-hd)                                   # rim opposite the handle
                phis = [(phi0 + k * np.pi / 9, 0.002 * abs(k)) for k in (0, 1, -1, 2, -2)]
                depth = 0.025
            else:
                dirs = self.grasp_dirs if self.grasp_dirs is not None else [-np.pi / 2]
                phis = []
                for k in range(16):
                    phi = -np.pi + k * np.pi / 8
                    dev = min(abs(wrap_pi(phi - d)) for d in dirs)
                    phis.append((phi, 0.004 * dev / (np.pi / 4)))
                depth = 0.018
            for phi, pref in phis:
                u = np.array([np.cos(phi), np.sin(phi)])
                add((cw[0] + u[0] * (r_out - 0.008), cw[1] + u[1] * (r_out - 0.008), rim_top - depth), phi, pref)
        elif sh.kind == "moka":
            # (a) the handle's outer bar, across its thickness, the hand just above the
            # handle; (b) across the top of the body at any angle, the hand above the lid's
            # knob (the body is 6.6-8.2 cm wide: only a few angles fit the open fingers)
            H = ex.scene.geom_points(ex.sim, self._handle_geoms(ex))
            Hl = (H - p) @ R
            r = np.linalg.norm(Hl[:, :2] - c[:2], axis=1)
            outer = H[r > 0.75 * r.max()]
            radial = _angle(outer[:, :2].mean(0) - cw[:2])
            hz = float(H[:, 2].max()) - 0.026
            ho = outer.mean(0)
            add((ho[0], ho[1], hz), radial + np.pi / 2, 0.0)
            gz = top - 0.026
            for k in range(12):
                add((cw[0], cw[1], gz), k * np.pi / 12, 0.004)
        else:
            raise ValueError(f"expert: no grasp model for object kind {sh.kind!r}")
        return out

    def _handle_geoms(self, ex) -> set:
        """Geoms of the object's handle (LIBERO's moka pot boxes g11-g15)."""
        m = ex.sim.model
        out = set()
        for g in ex.object_geoms(self.obj):
            n = m.geom_id2name(g) or ""
            if n.rsplit("_g", 1)[-1].isdigit() and 11 <= int(n.rsplit("_g", 1)[-1]) <= 15:
                out.add(g)
        return out

    def _score_grasps(self, ex) -> list:
        obs = ex.scene.points(ex.sim, without=[self.obj])
        tgt = ex.scene.points(ex.sim, of=[self.obj])
        min_extent = 0.001 if ex.shapes[self.obj].kind in ("mug", "bowl") else 0.012
        cands = self.grasp_candidates(ex)
        for g in cands:
            near = np.abs(obs[:, :2] - g.pos[:2]).max(1) < 0.25
            P = obs[near]
            close = np.linalg.norm(P[:, :2] - g.pos[:2], axis=1) < 0.12
            if close.any():   # descend from above the neighbours (up to MAX_HOVER)
                g.hover = float(np.clip(float(P[close, 2].max()) + FINGERTIP + 0.03 - g.pos[2], HOVER, MAX_HOVER))
            Rc = eef_frame(g.yaw)
            boxes = gripper_boxes(OPEN_WIDTH, sweep=g.hover)
            c = g.clear = min(clearance(P, g.pos, Rc, boxes), clearance(tgt, g.pos, Rc, boxes), CLEAR_CAP)
            q = (tgt - g.pos) @ Rc                 # something between the pads to squeeze
            slab = (np.abs(q[:, 1]) < 0.012) & (q[:, 2] > -0.02) & (q[:, 2] < 0.012) & (np.abs(q[:, 0]) < OPEN_WIDTH)
            if not slab.any() or np.ptp(q[slab, 0]) < min_extent:
                c = -1.0
            g.score = c - g.pref - 0.001 * abs(wrap_pi(g.yaw - YAW_REF))
        return sorted(cands, key=lambda g: -g.score)

    def choose_grasp(self, ex) -> Grasp:
        """The best-scoring grasp; once the gripper is committed to one (at it, below its
        hover height) that one is kept while it stays nearly as good."""
        cands = ex.cached(("grasp", self.obj, ex.scene_key()), lambda: self._score_grasps(ex))
        best = cands[0]
        pos, _ = ex.eef()
        yaw = ex.current_yaw()
        near = [g for g in cands if g.score >= best.score - 0.005
                and np.linalg.norm(pos[:2] - g.pos[:2]) < 0.02 and abs(wrap_pi(2 * (yaw - g.yaw))) < 0.6
                and pos[2] < g.pos[2] + g.hover - 0.02]
        g = min(near, key=lambda g: np.linalg.norm(pos[:2] - g.pos[:2])) if near else best
        return Grasp(g.pos, g.angle, closing_yaw(g.angle, yaw), g.pref, g.hover, g.score, g.clear)

    # -- placement ---------------------------------------------------------------------------
    def _dest(self, ex):
        """(owner, centre (3,), half sizes (3,) or None, z range or None) of the destination."""
        if self.dest_kind == "site":
            site = ex.inner.object_sites_dict[self.dest]
            c = np.array(ex.sim.data.get_site_xpos(self.dest))
            half = np.abs(np.array(ex.sim.data.get_site_xmat(self.dest)) @ np.asarray(site.size, float))
            return site.parent_name, c, half
        p, _ = ex.body_pose(self.dest)
        return self.dest, p, None

    def bottom(self, ex) -> float:
        return float(ex.scene.points(ex.sim, of=[self.obj])[:, 2].min())

    def _score_places(self, ex, carry_bot):
        owner, c, half = self._dest(ex)
        pos, R = ex.eef()
        op, _ = ex.obj_pose(self.obj)
        objP = ex.scene.points(ex.sim, of=[self.obj])
        bot = float(objP[:, 2].min())
        q = (objP - pos) @ R
        held_boxes = _layer_boxes(q)
        obs = ex.scene.points(ex.sim, without=[self.obj])
        own = ex.scene.points(ex.sim, of=[owner])
        others = ex.scene.points(ex.sim, without=[self.obj, owner])
        # a region of the table itself (no movable owner, e.g. task 6's right of the plate):
        # nothing to clear, the support is the region's floor
        rim = float(own[:, 2].max()) if len(own) else float(c[2])
        if half is not None:
            hx, hy = max(half[0] - 0.01, 0.0), max(half[1] - 0.01, 0.0)
            gx = np.linspace(-hx, hx, max(1, min(9, int(2 * hx / 0.012) + 1)))
            gy = np.linspace(-hy, hy, max(1, min(9, int(2 * hy / 0.012) + 1)))
            offs = [(x, y) for x in gx for y in gy]
        else:
            r = self.radius
            offs = [(x, y) for x in np.arange(-r, r + 1e-9, 0.01) for y in np.arange(-r, r + 1e-9, 0.01)
                    if x * x + y * y <= r * r + 1e-9] + [(0.0, 0.0)]
        pref_xy = c[:2] + self.offset
        width = ex.finger_width()

        def score(cand, zr=None):
            # the support: the destination's top under the middle of the object (walls
            # beside it are obstacles, not support) -- or an object already standing there
            inside = np.linalg.norm(own[:, :2] - cand, axis=1) < SUPPORT_RADIUS
            if half is not None and self.pred[0] == "in":
                # inside a container region: its floor, in the region's lower half (a wall's
                # top beside the floor is not a support)
                inside &= (own[:, 2] > c[2] - half[2] - 0.01) & (own[:, 2] < c[2])
            tops = list(own[inside, 2])
            on = np.linalg.norm(others[:, :2] - cand, axis=1) < SUPPORT_RADIUS
            if half is not None:
                on &= others[:, 2] < c[2] + half[2]
            tops += list(others[on, 2])
            support = float(max(tops)) if tops else (c[2] - half[2] if half is not None else rim)
            if self.place_z is not None:
                support = float(self.place_z)
            if zr is None:
                zr = rim + self.drop_gap if self.release == "drop" else support + self.release_below
            e = np.array([pos[0] + cand[0] - op[0], pos[1] + cand[1] - op[1], pos[2] + zr - bot])
            up = max(0.0, carry_bot - zr)
            hb = held_boxes.copy()
            hb[:, 0, 2] -= up                       # every layer passes the heights above it
            if self.release == "drop":
                hb[-1, 1, 2] += zr - support        # the lowest layer falls onto the support
            boxes = np.concatenate([gripper_boxes(width, sweep=up), hb])
            P = obs[(obs[:, 2] > support + 0.004) & (np.abs(obs[:, :2] - e[:2]).max(1) < 0.3)]
            cl = min(clearance(P, e, R, boxes), CLEAR_CAP)
            return (cl - 0.1 * float(np.linalg.norm(cand - pref_xy)), cand, zr, support)

        base = c[:2] + (self.offset if half is None else 0.0)   # a region's grid covers it all
        out = [score(base + np.array([ox, oy])) for ox, oy in offs]
        best = max(out, key=lambda s: s[0])
        if half is not None:
            # refine around the best grid point (3 mm steps): windows can be a few mm wide
            fine = np.arange(-0.009, 0.0091, 0.003)
            out += [score(best[1] + np.array([dx, dy])) for dx in fine for dy in fine if dx or dy]
        out.sort(key=lambda s: -s[0])
        if self.release == "drop":
            # drop from as low as the gripper stays clear (the hand is 21 cm wide: over a
            # container it must stay above the rim), not from the rim's height
            sc, cand, zr, support = out[0]
            for z in np.arange(support + self.release_below, zr, 0.01):
                low = score(cand, z)
                if low[0] >= sc - 0.012 and low[0] > 0.0:
                    out.insert(0, low)
                    break
        self.last_places = out
        return out[0]

    def choose_place(self, ex, carry_bot):
        """(object xy, release height of its bottom, support height) of the placement."""
        owner, _, _ = self._dest(ex)
        pos, R = ex.eef()
        objP = ex.scene.points(ex.sim, of=[self.obj])
        q = (objP - pos) @ R
        key = ("place", self.obj, tuple(np.round(np.r_[q.min(0), q.max(0)] / 0.01).astype(int)),
               int(round(carry_bot / 0.01)),
               ex.scene_key(without=[self.obj]))
        _, cand, zr, support = ex.cached(key, lambda: self._score_places(ex, carry_bot))
        return cand, zr, support

    def target(self, ex):
        pos, _ = ex.eef()
        held = ex.held(self.obj)
        op, _ = ex.obj_pose(self.obj)
        if not held:
            if ex.pred(self.pred):                 # placed, still touching: open and rise
                self.phase = "release"
                return Target(pos + np.array([0, 0, 0.05]), ex.current_yaw(), -1.0)
            g = self.choose_grasp(ex)
            return _approach(ex, g.pos, g.yaw, g.hover, self, geoms=ex.object_geoms(self.obj))
        # held: lift, carry, lower, release
        yaw = ex.current_yaw()
        bot = self.bottom(ex)
        owner, _, _ = self._dest(ex)
        if self.carry_z is not None:
            carry = float(self.carry_z)
        else:
            carry = float(ex.scene.points(ex.sim, of=[owner])[:, 2].max()) + 0.04
        goal, zr, support = self.choose_place(ex, carry)
        if self.release == "drop":
            carry = max(carry, zr + 0.02)
        d = goal - op[:2]
        dist = np.linalg.norm(d)
        tol = 0.03 if self.release == "drop" else 0.015
        if ex.finger_opening_speed() > OPENING_SPEED and dist <= 0.03:   # a release has begun: finish it
            self.phase = "open"
            return Target(pos, yaw, -1.0)
        touch = (self.release == "lower" and dist <= tol and bot < zr + 0.02
                 and owner is not None and ex.in_contact(ex.object_geoms(self.obj), ex.object_geoms(owner)))
        if dist <= tol and (bot <= zr + 0.003 or touch):
            self.phase = "open"
            return Target(pos, yaw, -1.0)
        if dist > (0.015 if bot > zr + 0.03 else 0.03):
            if bot < carry - 0.02:
                self.phase = "lift"
                return Target(np.array([pos[0], pos[1], pos[2] + (carry - bot) + 0.01]), yaw, 1.0)
            self.phase = "carry"
            return Target(np.array([pos[0] + d[0], pos[1] + d[1], pos[2] + (carry - bot)]), yaw, 1.0)
        self.phase = "lower"
        return Target(np.array([pos[0] + d[0], pos[1] + d[1], pos[2] - (bot - zr) - 0.01]), yaw, 1.0)


def _body_geoms(ex: ScriptedExpert, body_id: int) -> set:
    m = ex.sim.model
    return {g for g in range(m.ngeom) if m.geom_bodyid[g] == body_id
            and (m.geom_contype[g] or m.geom_conaffinity[g])}


class TurnKnob(Skill):
    """Grasp the stove knob's fin across its thickness and twist it on (joint ``joint``
    ≥ ``on_at`` rad; the BDDL ``turnon`` holds from 0.5).

    The fin, its direction and its height come from the knob body's collision geoms: the
    geoms that rise above the knob's dial (the lower ring) form the fin; the fingers close
    across the fin's principal axis, with the fingertips above the dial. The twist turns the
    wrist about the knob's axis in the joint's positive sense (with the knob joint's axis
    pointing up: counter-clockwise seen from above).
    """

    def __init__(self, joint="flat_stove_1_button", on_at=0.8, pred=("turnon", "flat_stove_1")):
        self.joint, self.on_at, self.pred = joint, on_at, list(pred)

    def _q(self, ex):
        return float(ex.sim.data.qpos[ex.sim.model.get_joint_qpos_addr(self.joint)])

    def knob(self, ex):
        """(grasp point (3,), closing-axis angle, fin geoms, twist sign) from the knob geoms."""
        m, d = ex.sim.model, ex.sim.data
        jid = m.joint_name2id(self.joint)
        key = ("knob", self.joint, int(round(self._q(ex) / 0.02)))

        def measure():
            geoms = _body_geoms(ex, int(m.jnt_bodyid[jid]))
            anchor = np.array(d.xanchor[jid])
            P = np.concatenate([ex.scene.geom_points(ex.sim, {g}) for g in geoms])
            h = P[:, 2] - anchor[2]
            top = float(h.max())
            dial = float(h[h < 0.4 * top].max())            # the ring the fin stands on
            fin_g = {g for g in geoms if (ex.scene.geom_points(ex.sim, {g})[:, 2] - anchor[2]).max() > 0.6 * top}
            F = P[h > dial + 0.002, :2]
            ev, evec = np.linalg.eigh(np.cov((F - F.mean(0)).T))
            major = evec[:, int(np.argmax(ev))]
            gz = anchor[2] + max(top - 0.022, dial + FINGERTIP + 0.004)
            sign = float(np.sign(d.xaxis[jid][2]) or 1.0)
            return np.array([anchor[0], anchor[1], gz]), _angle(major) + np.pi / 2, fin_g, sign

        return ex.cached(key, measure)

    def done(self, ex):
        if not ex.pred(self.pred) or self._q(ex) < 0.5:
            return False
        _, _, fin, _ = self.knob(ex)
        l, r = ex.touching(fin, pads_only=False)
        return not (l or r)

    def target(self, ex):
        grasp, angle, fin, sign = self.knob(ex)
        q = self._q(ex)
        pos, _ = ex.eef()
        l, r = ex.touching(fin, pads_only=False)
        if q >= self.on_at or (q >= 0.5 and ex.pred(self.pred) and not (l and r)):
            self.phase = "release"
            return Target(np.array([pos[0], pos[1], max(pos[2], grasp[2] + 0.06) + 0.03]), ex.current_yaw(), -1.0)
        if (l or r) and ex.finger_width() < OPEN_WIDTH - 0.008 and np.linalg.norm(pos[:2] - grasp[:2]) < 0.015:
            self.phase = "twist"               # closed on the fin (one finger may slip)
            return Target(grasp, ex.current_yaw() + sign * 0.35, 1.0)
        # start the twist from a yaw below the reference so it ends near it
        yaw = closing_yaw(angle, ex.current_yaw(), YAW_REF - sign * 0.4)
        return _approach(ex, grasp, yaw, 0.08, self)


def _drawer_axes(ex: ScriptedExpert, joint: str, goal_q: float):
    """(q, push direction (3,) towards ``goal_q`` along the slide joint, lateral (3,), the
    drawer body's collision points) of a drawer joint."""
    m, d = ex.sim.model, ex.sim.data
    jid = m.joint_name2id(joint)
    q = float(d.qpos[m.get_joint_qpos_addr(joint)])
    ax = np.array(d.xaxis[jid])
    ax[2] = 0.0
    ax /= np.linalg.norm(ax)
    push = ax * (1.0 if goal_q >= q else -1.0)
    lat = np.array([-push[1], push[0], 0.0])
    P = ex.scene.geom_points(ex.sim, _body_geoms(ex, int(m.jnt_bodyid[jid])))
    return q, push, lat, P


def _pitched(yaw: float, push: np.ndarray, pitch: float) -> np.ndarray:
    """Orientation of the downward gripper at ``yaw`` tilted ``pitch`` rad about its closing
    axis so that the fingertips move towards ``push``."""
    R0 = eef_frame(yaw)
    a = (-1.0 if R0[:, 1] @ push > 0 else 1.0) * pitch
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return R0 @ Rx


class CloseDrawer(Skill):
    """Push the drawer of joint ``joint`` closed (until the BDDL ``close`` predicate holds).

    The push point is the middle of the drawer's front (its frontmost collision points, e.g.
    the handle, along the joint axis; their lateral centre and height); the fingers are
    closed, their closing axis across the push direction, and the gripper pitched
    ``pitch`` rad forward so that the fingertips lead and the hand (2.3 cm thicker than the
    fingers) stays behind them -- vertical, the hand would hit the next drawer's handle
    before this drawer is home.
    """

    def __init__(self, joint="white_cabinet_1_bottom_level", pred=("close", "white_cabinet_1_bottom_region"),
                 pitch=0.7, closed_q=0.004):
        self.joint, self.pred, self.pitch, self.closed_q = joint, list(pred), pitch, closed_q

    def done(self, ex):
        return ex.pred(self.pred)

    def target(self, ex):
        _, push, lat, P = _drawer_axes(ex, self.joint, self.closed_q)
        s = P @ push
        front = P[s < s.min() + 0.012]
        pt = push * s.min() + lat * float((front @ lat).mean())
        pt[2] = float(front[:, 2].mean())
        top = float(P[:, 2].max())
        yaw = closing_yaw(_angle(lat), ex.current_yaw())
        R = _pitched(yaw, push, self.pitch)
        # the fingertip point that leads the push, in the eef frame
        tip_local = np.array([0.0, FINGER_HALF_Y * np.sign((R @ [0, 1, 0]) @ push), FINGERTIP])
        tip_off = R @ tip_local
        pos, R_now = ex.eef()
        tip = pos + R_now @ tip_local
        e_s, e_l, e_z = float((tip - pt) @ push), float((tip - pt) @ lat), float(tip[2] - pt[2])
        pre = pt - 0.04 * push               # inside the push window below, with margin
        if abs(e_l) < 0.02 and abs(e_z) < 0.02 and -0.07 < e_s < 0.02:
            self.phase = "push"
            return Target(pt + 0.04 * push - tip_off, yaw, 1.0, R)
        over = e_s > -0.015                  # the fingertips over (or beside) the drawer
        if over and tip[2] < top + 0.03:
            self.phase = "clear"               # back off upwards
            return Target(np.array([tip[0], tip[1], top + 0.08]) - 0.04 * push - tip_off, yaw, 1.0, R)
        if abs(e_l) > 0.015 or over:
            self.phase = "move"                # over the drawer: stay above it
            z = max(tip[2], pt[2], top + 0.05 if over else pt[2])
            return Target(np.array([pre[0], pre[1], z]) - tip_off, yaw, 1.0, R)
        self.phase = "descend"
        return Target(np.array([pre[0], pre[1], pt[2]]) - tip_off, yaw, 1.0, R)


class OpenDrawer(Skill):
    """Pull the drawer of joint ``joint`` out to ``open_q`` by pushing the inner face of its
    front panel from inside (closed fingers, vertical gripper, the hand just above the
    panel). Task 3 opens the bottom drawer from -0.146 to its limit (-0.16): the bowl's rim
    (10.7 cm) then passes between the panel and the next drawer's handle (11.5 cm instead
    of 10.1 cm apart).

    ``region``: the drawer's region site (its centre: the inside of the drawer).
    """

    def __init__(self, joint="white_cabinet_1_bottom_level", region="white_cabinet_1_bottom_region",
                 open_q=-0.157, until=None):
        self.joint, self.region, self.open_q = joint, region, open_q
        self.until = None if until is None else list(until)

    def _q(self, ex):
        return float(ex.sim.data.qpos[ex.sim.model.get_joint_qpos_addr(self.joint)])

    def done(self, ex):
        """Open enough -- or no longer needed (``until``, e.g. the bowl is in the drawer)."""
        return self._q(ex) <= self.open_q or (self.until is not None and ex.pred(self.until))

    def target(self, ex):
        _, push, lat, P = _drawer_axes(ex, self.joint, self.open_q)
        c = np.array(ex.sim.data.get_site_xpos(self.region))
        rel = P - c
        band = (np.abs(rel @ lat) < 0.03) & (rel[:, 2] > -0.01) & (rel @ push > 0)
        s = float((rel[band] @ push).min())
        face = P[band][(rel[band] @ push) < s + 0.004]
        top = float(face[:, 2].max())
        pt = c + s * push
        pt[2] = top - FINGERTIP - 0.012               # the hand 8 mm above the panel's top
        yaw = closing_yaw(_angle(lat), ex.current_yaw())
        R = eef_frame(yaw)
        tip_local = np.array([0.0, FINGER_HALF_Y * np.sign((R @ [0, 1, 0]) @ push), 0.0])
        tip_off = R @ tip_local
        pos, R_now = ex.eef()
        tip = pos + R_now @ tip_local
        e_s, e_l, e_z = float((tip - pt) @ push), float((tip - pt) @ lat), float(tip[2] - pt[2])
        pre = pt - 0.04 * push
        if abs(e_l) < 0.02 and abs(e_z) < 0.015 and -0.05 < e_s < 0.02:
            self.phase = "push"
            return Target(pt + 0.03 * push - tip_off, yaw, 1.0)
        if abs(e_l) < 0.015 and -0.06 < e_s < -0.02:
            self.phase = "descend"
            return Target(np.array([pre[0], pre[1], pt[2]]) - tip_off, yaw, 1.0)
        if pos[2] < top + 0.03:
            self.phase = "rise"
            return Target(np.array([pos[0], pos[1], top + 0.06]), yaw, 1.0)
        self.phase = "move"
        return Target(np.array([pre[0], pre[1], max(pos[2], top + 0.05)]) - tip_off, yaw, 1.0)


def _basket_plan(a, b):
    return [PickPlace(o, ["in", o, "basket_1_contain_region"], "basket_1_contain_region", release="drop",
                      carry_z=0.62) for o in (a, b)]


TASK_PLANS = {
    # dropped into the basket from as low as the hand stays above its rim; two 6.2 x 7.3 cm
    # cans do not fit side by side in its 12.4 x 13.4 cm: the second lands on the first
    0: _basket_plan("alphabet_soup_1", "tomato_sauce_1"),
    1: _basket_plan("cream_cheese_1", "butter_1"),
    2: [TurnKnob(),
        PickPlace("moka_pot_1", ["on", "moka_pot_1", "flat_stove_1_cook_region"], "flat_stove_1_cook_region",
                  carry_z=1.0)],
    3: [OpenDrawer(until=["in", "akita_black_bowl_1", "white_cabinet_1_bottom_region"]),
        PickPlace("akita_black_bowl_1", ["in", "akita_black_bowl_1", "white_cabinet_1_bottom_region"],
                  "white_cabinet_1_bottom_region", carry_z=1.0, grasp_dirs=[0.0, np.pi]),
        CloseDrawer()],
    4: [PickPlace("porcelain_mug_1", ["on", "porcelain_mug_1", "plate_1"], "plate_1", dest_kind="body",
                  carry_z=0.56),
        PickPlace("white_yellow_mug_1", ["on", "white_yellow_mug_1", "plate_2"], "plate_2", dest_kind="body",
                  carry_z=0.56)],
    6: [PickPlace("porcelain_mug_1", ["on", "porcelain_mug_1", "plate_1"], "plate_1", dest_kind="body",
                  carry_z=0.56),
        PickPlace("chocolate_pudding_1", ["on", "chocolate_pudding_1", "living_room_table_plate_right_region"],
                  "living_room_table_plate_right_region", carry_z=0.56)],
    7: _basket_plan("alphabet_soup_1", "cream_cheese_1"),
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


def goal_status(inner) -> dict:
    """{"pred args": bool} for every goal predicate of the task's BDDL (its current truth)."""
    return {" ".join(map(str, g)): bool(inner._eval_predicate(list(g)))
            for g in inner.parsed_problem["goal_state"]}


def run_expert_episode(env, init_state, task_id: int, max_steps: int = 520, seed: int = 0,
                       num_steps_wait: int = 10, noise: float = 0.0, rng=None, on_step=None) -> dict:
    """One expert episode on ``env`` (an ``OffScreenRenderEnv``).

    ``init_state``: a benchmark init state (``env.seed(seed); env.reset(); set_init_state``),
    or ``None`` for a fresh placement drawn by LIBERO's own sampler (``env.seed(seed);
    env.reset()``: the BDDL regions, seeded). ``noise``: std of Gaussian noise added to the
    executed arm dims (labels stay clean); ``on_step(t, obs, label, executed)`` is called
    before each step. Returns ``{"success", "steps", "phase", "goals"}``: ``phase`` is the
    expert's skill:phase at the end, ``goals`` the truth of each BDDL goal predicate then."""
    env.seed(seed)
    obs = env.reset()
    if init_state is not None:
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
    return {"success": success, "steps": t + 1, "phase": ex.phase, "goals": goal_status(env.env)}
