"""LIBERO environment from the study config (suite, task, init states, camera, headless GL).

Usage::

    with LiberoEnv(cfg, task_id=0) as env:       # env.close() always runs
        obs = env.reset(reset_id=3, seed=7)      # env.seed, env.reset, set_init_state, warm-up
        # LiberoEnv(cfg, 0, placement="fresh").reset(1000, 7): LIBERO's sampler, env.seed(1000)
        obs, reward, done, info = env.step(action)
        env.task.targets, env.task.goal_regions  # from the BDDL goal predicates
        env.object_positions()                   # {name: (3,)} real body positions
        env.world_state()                        # the trace's world row (collect/progress.py)

Only the cameras the policy reads are rendered (``camera_names=["agentview"]``). The render
backend (``env.render_backend``: egl | osmesa) is set through ``MUJOCO_GL`` and
``PYOPENGL_PLATFORM`` before mujoco is first imported. ``env.render`` (multisampling, frustum
culling, visual-mesh simplification: :mod:`earlywarn.collect.render`) is applied to every model
the hard reset compiles, before its render context uploads it; ``env.observables`` lists the
robosuite observables that are computed (the rest are disabled; ``all`` keeps robosuite's).
Neither changes the simulation.
"""
from __future__ import annotations

import gc
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from earlywarn.collect.render import FrustumCuller, RenderSettings, cull_blockers, simplify_model_meshes

#: dummy action of the upstream evaluation's wait steps (zero motion, gripper open)
DUMMY_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)
CAMERA = "agentview"
IMAGE_KEY = f"{CAMERA}_image"


#: what the study reads from an observation: the policy camera and the mini-VLA's proprio keys
#: (``earlywarn.policies.minivla.policy.PROPRIO_KEYS``); the default of ``env.observables``
STUDY_OBSERVABLES = (IMAGE_KEY, "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


class EnvError(RuntimeError):
    """The LIBERO environment could not be built or driven."""


def configure_rendering(backend: str) -> None:
    """Set the headless GL backend (``egl`` | ``osmesa``) before mujoco is imported."""
    if backend not in ("egl", "osmesa"):
        raise EnvError(f"env.render_backend = {backend!r} is not allowed (allowed values: egl, osmesa)")
    if "mujoco" in sys.modules:
        cur = os.environ.get("MUJOCO_GL")
        if cur and cur != backend:
            raise EnvError(f"env: mujoco was already imported with MUJOCO_GL={cur}, "
                           f"cannot switch to {backend} in this process")
    os.environ["MUJOCO_GL"] = backend
    os.environ["PYOPENGL_PLATFORM"] = backend


@dataclass
class TaskInfo:
    """Metadata of one LIBERO task, read from its BDDL problem.

    ``goal`` is the list of goal predicates (e.g. ``["in", "alphabet_soup_1",
    "basket_1_contain_region"]``); ``targets`` the movable objects that binary goal predicates
    place (first argument), ``goal_regions`` their destination (second argument) per target.
    """

    suite: str
    task_id: int
    name: str
    instruction: str
    bddl_file: str
    goal: list
    objects: list
    fixtures: list
    regions: list
    targets: list
    goal_regions: dict = field(default_factory=dict)
    n_init_states: int = 0

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def goal_targets(goal: list, movable: list) -> tuple[list, dict]:
    """Targets and their goal regions from BDDL goal predicates.

    Parameters
    ----------
    goal : list of predicates ``[name, arg1]`` or ``[name, arg1, arg2]``.
    movable : names of the movable objects of the problem.

    Returns ``(targets, {target: [regions]})`` in goal order; unary predicates (``turnon``,
    ``close``) name fixtures and give no target.
    """
    targets: list = []
    regions: dict = {}
    for pred in goal:
        if len(pred) == 3 and pred[1] in movable:
            if pred[1] not in targets:
                targets.append(pred[1])
            regions.setdefault(pred[1], []).append(pred[2])
    return targets, regions


def load_task(suite: str, task_id: int) -> tuple[Any, Any]:
    """(libero benchmark object, Task) for ``suite``/``task_id``."""
    from libero.libero import benchmark
    bench = benchmark.get_benchmark_dict()[suite]()
    if not 0 <= task_id < bench.n_tasks:
        raise EnvError(f"env.tasks has task {task_id}, suite {suite} has tasks 0..{bench.n_tasks - 1}")
    return bench, bench.get_task(task_id)


def _fresh_python_state(inner) -> None:
    """Before a reset that reuses the compiled model: give the Python objects that a hard reset
    would have rebuilt (in ``_load_model``) and that keep state across episodes their freshly
    built values. The only such state in robosuite 1.4 / LIBERO is a gripper's smoothed command
    ``current_action`` (``GripperModel.__init__``: zeros); everything else is reset by
    ``_reset_internal`` in both paths (robots and controllers, observables, placements, fixture
    poses): a recursive comparison of every attribute of the env's robosuite and LIBERO objects
    after both kinds of reset (tasks 2 and 4, ad hoc) found this one only, besides LIBERO's
    ``visualization_sites_list``, which every hard reset extends with duplicates (no effect).
    ``tests/collect/test_env_reset.py`` compares the MuJoCo state, model parameters,
    observations and rewards after both kinds of reset."""
    for robot in inner.robots:
        grippers = robot.gripper.values() if isinstance(robot.gripper, dict) else [robot.gripper]
        for g in grippers:
            g.current_action = np.zeros(g.dof)


class LiberoEnv:
    """One LIBERO task's ``OffScreenRenderEnv``, built from a validated config.

    Parameters
    ----------
    cfg : validated study config (uses ``env.*``).
    task_id : index into the suite.
    camera_size : override of ``env.camera_size`` (rendered side, pixels).
    render : render the policy camera into the observation (``False``: physics only, for
        scripted tests of the world state; ``obs`` then has no image).
    settings : override of ``env.render`` (:class:`~earlywarn.collect.render.RenderSettings`).
    observables : override of ``env.observables`` (a list of robosuite observable names, or
        ``"all"``).
    placement : ``"benchmark"`` or ``"fresh"`` (default: a shard config's ``env.placement``, else
        ``"benchmark"``). benchmark: :meth:`reset` loads benchmark init state ``reset_id``; ``"fresh"``: ``reset_id`` is a
        placement seed and the scene is drawn by LIBERO's own sampler (``env.seed(reset_id);
        env.reset()``, no init state: :mod:`earlywarn.collect.placement`).
    reuse_model : True (default): the first :meth:`reset` is robosuite's hard reset (the MJCF
        model is generated and compiled, ``settings`` applied, the render context made); every
        later one reuses that compiled model, its simplified meshes and its render context
        (robosuite's ``hard_reset=False`` path: ``mj_resetData``, then the same
        ``_reset_internal`` and placement draws), which gives the same simulator state, model
        parameters and observations as a hard reset (``tests/collect/test_env_reset.py``).
        False: every reset is a hard reset (the behaviour before 2026-12-21).

    Attributes
    ----------
    render_info : dict of the last reset: the settings, ``culling`` (on, or why it is off) and
        the visual-mesh triangle counts before and after simplification.
    placement_state : (1 + nq + nv,) float64 flattened MuJoCo state the last reset started from
        (before the warm-up steps): the benchmark init state, or the fresh draw.
    hard_resets, soft_resets : how many resets of each kind this env has done.
    """

    def __init__(self, cfg: dict, task_id: int, camera_size: int | None = None, render: bool = True,
                 settings: RenderSettings | None = None, observables=None, placement: str | None = None,
                 reuse_model: bool = True):
        from earlywarn.collect.placement import PLACEMENTS

        ecfg = cfg["env"]
        self.placement = str(placement or ecfg.get("placement") or "benchmark")
        if self.placement not in PLACEMENTS:
            raise EnvError(f"env: placement {self.placement!r} is not allowed (allowed values: {', '.join(PLACEMENTS)})")
        self.placement_state = None
        configure_rendering(ecfg["render_backend"])
        self.suite = ecfg["suite"]
        self.task_id = int(task_id)
        self.camera_size = int(camera_size or ecfg["camera_size"])
        self.num_steps_wait = int(ecfg["num_steps_wait"])
        self.max_steps = int(ecfg["max_steps"])
        self.render = bool(render)
        self.settings = settings or RenderSettings.from_config(ecfg)
        self.observables = observables if observables is not None else ecfg.get("observables", list(STUDY_OBSERVABLES))
        self.render_info: dict = {}
        self.reuse_model = bool(reuse_model)
        self._compiled = False         # a model compiled through _hook_model is loaded (reusable)
        self._ctx = None               # the render context the culler is installed on
        self._culler = None
        self.hard_resets = self.soft_resets = 0
        self.release_old_context = True   # False only to reproduce the pre-2026-12-21 hard reset
        from libero.libero import get_libero_path
        from libero.libero.envs import OffScreenRenderEnv

        bench, task = load_task(self.suite, self.task_id)
        self.bddl_file = str(Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file)
        self.init_states = bench.get_task_init_states(self.task_id)
        self._env = None
        self._gt = None
        try:
            self._env = OffScreenRenderEnv(
                bddl_file_name=self.bddl_file, camera_heights=self.camera_size,
                camera_widths=self.camera_size, camera_names=[CAMERA], use_camera_obs=self.render,
                # robosuite refuses steps past its horizon; keep it beyond warm-up + max_steps
                horizon=max(1000, self.num_steps_wait + self.max_steps + 1))
        except Exception as err:  # one line, naming what failed
            raise EnvError(f"env: cannot build LIBERO task {self.suite}/{task_id} "
                           f"(MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {type(err).__name__}: {err}") from err
        inner = self._env.env
        self._apply_observables(inner)
        self._hook_model(inner)
        prob = inner.parsed_problem
        movable = list(inner.objects_dict)
        targets, regions = goal_targets(prob["goal_state"], movable)
        self.task = TaskInfo(
            suite=self.suite, task_id=self.task_id, name=task.name, instruction=task.language,
            bddl_file=self.bddl_file, goal=[list(p) for p in prob["goal_state"]], objects=movable,
            fixtures=list(inner.fixtures_dict), regions=sorted(prob["regions"]), targets=targets,
            goal_regions=regions, n_init_states=len(self.init_states))

    # -- render settings and observables ------------------------------------------------
    def _check_observables(self, inner) -> None:
        if self.observables == "all":
            return
        names = list(inner._observables)
        if not self.render:
            names.append(IMAGE_KEY)        # not built without a camera; fine to list
        bad = [o for o in self.observables if o not in names]
        if bad:
            raise EnvError(f"env.observables has {bad[0]!r}, which task {self.suite}/{self.task_id} does not "
                           f"have (allowed values: all, or some of {', '.join(names)})")

    def _apply_observables(self, inner) -> None:
        # only here, before a hard reset: set_enabled resets the observable's sampling clock, and
        # every hard reset resets all of them anyway (the Observable objects and their flags
        # persist), so the kept ones sample at the same substep as with robosuite's full set
        self._check_observables(inner)
        keep = None if self.observables == "all" else set(self.observables)
        for name, ob in inner._observables.items():
            ob.set_enabled(keep is None or name in keep)

    def configure(self, settings: RenderSettings | None = None, observables=None) -> None:
        """Change the render settings and/or the observables; they take effect at the next
        :meth:`reset` (its hard reset recompiles the model). For benchmarks and tests that
        compare settings in one process (one GL context)."""
        if settings is not None:
            self.settings = settings
            self._compiled = False      # the next reset recompiles (hard) to apply them
        if observables is not None:
            self.observables = observables
            self._apply_observables(self.inner)

    def _hook_model(self, inner) -> None:
        """Apply ``settings`` to every model the robosuite env compiles (hard resets call
        ``_initialize_sim``; its render context is made afterwards, in ``_reset_internal``)."""
        init = inner._initialize_sim

        def initialize_sim(*args, **kwargs):
            # the previous sim (destroyed by the hard reset) and its render context form reference
            # cycles; freed later by the cyclic GC, the context's __del__ would delete GL objects of,
            # and release (eglReleaseThread), the NEW context made next: garbage frames from then
            # on. Free them here, while the old GL context is still the current one.
            self._culler = self._ctx = None
            if self.release_old_context:
                gc.collect()
            init(*args, **kwargs)
            st = self.settings
            m = inner.sim.model._model
            m.vis.quality.offsamples = st.multisample
            info = {**st.to_dict(), "faces_before": None, "faces_after": None}
            if st.mesh_cell > 0:
                info.update(simplify_model_meshes(m, st.mesh_cell))
            self.render_info = info
            self._compiled = True
        inner._initialize_sim = initialize_sim

    def _after_reset(self) -> None:
        """Per hard reset: the observables switch, and culling on the new render context."""
        inner = self._env.env
        if not self.render:
            return
        sim = inner.sim
        ctx = sim._render_context_offscreen
        if ctx is self._ctx:
            return                       # a reused model: its context and culler stay as they are
        self._ctx = ctx
        why = cull_blockers(sim.model._model)
        if not self.settings.frustum_cull:
            self.render_info["culling"] = "off"
        elif why:
            self.render_info["culling"] = f"off ({why[0]})"
        else:
            culler = FrustumCuller(sim.model._model, sim.data._data, ctx.vopt)
            self.render_info["culling"] = "on" if culler.install(ctx) else "off (no hidden geom group)"
            self._culler = culler

    # -- context manager: close always ------------------------------------------------
    def __enter__(self) -> "LiberoEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._env is not None:
            env, self._env = self._env, None
            self._culler = self._ctx = None
            env.close()
            del env
            if self.release_old_context:
                gc.collect()        # free the render context now (see _hook_model), not during a later env's life
        self._gt = None

    @property
    def nq(self) -> int:
        """Generalised positions of the compiled model (the qpos block of a flattened state)."""
        return int(self.inner.sim.model.nq)

    @property
    def inner(self):
        """The robosuite problem env (``OffScreenRenderEnv.env``)."""
        if self._env is None:
            raise EnvError("env: used after close()")
        return self._env.env

    # -- episode ----------------------------------------------------------------------
    def reset(self, reset_id: int, seed: int, warmup: bool = True) -> dict:
        """Seed, reset, load init state ``reset_id``, run ``num_steps_wait`` dummy steps.

        With ``placement="fresh"`` the env is seeded with ``reset_id`` (the placement seed; the
        collection ``seed`` keys the shift RNG only) and the hard reset's own draw is the scene.
        Returns the observation after the warm-up."""
        fresh = self.placement == "fresh"
        if fresh and int(reset_id) < 0:
            raise EnvError(f"env: placement seed {reset_id} is negative")
        if not fresh and not 0 <= reset_id < len(self.init_states):
            raise EnvError(f"env: reset {reset_id} is out of range (task has {len(self.init_states)} init states)")
        self._env.seed(int(reset_id) if fresh else int(seed))
        # hard reset: the model is generated and compiled, the sim and render context rebuilt;
        # soft (a model of these settings is loaded): mj_resetData on it, then the same
        # _reset_internal (robot, controller, placement draws, fixture poses) as a hard reset
        soft = self.reuse_model and self._compiled
        inner = self.inner
        if soft:
            _fresh_python_state(inner)
        inner.hard_reset = not soft
        try:
            self._env.reset()       # no state of the previous episode carries over either way
        finally:
            inner.hard_reset = True
        if soft:
            self.soft_resets += 1
        else:
            self.hard_resets += 1
        self._after_reset()
        self._gt = None
        # a fresh scene is the reset's own draw; either way the first observation is made from
        # the loaded state after the render context is set up (the same path for both)
        state = self.inner.sim.get_state().flatten() if fresh else self.init_states[reset_id]
        self.placement_state = np.array(state, dtype=np.float64)
        obs = self._env.set_init_state(self.placement_state)
        if warmup:
            for _ in range(self.num_steps_wait):
                obs, _, _, _ = self._env.step(DUMMY_ACTION)
        return obs

    def step(self, action: np.ndarray):
        """(7,) action → (obs, reward, done, info). ``done`` is the task's success rule."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,):
            raise EnvError(f"env: action has shape {a.shape}, expected (7,)")
        return self._env.step(a)

    def check_success(self) -> bool:
        return bool(self._env.check_success())

    # -- privileged state (the trace's world state, scripted tests) ---------------------
    def object_positions(self) -> dict:
        """{movable object name: (3,) float64 world position of its root body}."""
        inner = self.inner
        xpos = inner.sim.data.body_xpos
        return {n: np.array(xpos[inner.obj_body_id[n]]) for n in self.task.objects}

    def eef_pos(self) -> np.ndarray:
        inner = self.inner
        return np.array(inner.sim.data.site_xpos[inner.robots[0].eef_site_id])

    def _grasp_tables(self):
        if getattr(self, "_gt", None) is None:
            inner = self.inner
            model = inner.sim.model
            g = inner.robots[0].gripper.important_geoms
            pads = [{model.geom_name2id(n) for n in g[k]} for k in ("left_fingerpad", "right_fingerpad")]
            owner = {}
            for n in self.task.objects:
                for gn in inner.objects_dict[n].contact_geoms:
                    owner[model.geom_name2id(gn)] = n
            self._gt = (pads, owner)
        return self._gt

    def pad_contacts(self) -> dict:
        """{movable object: {"l", "r"}}: which finger pads touch it now (robosuite's
        ``_check_grasp`` contact rule, for all objects in one pass over the active contacts)."""
        (left, right), owner = self._grasp_tables()
        data = self.inner.sim.data
        touch: dict = {}
        for i in range(data.ncon):
            c = data.contact[i]
            for a, b in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if b in owner:
                    if a in left:
                        touch.setdefault(owner[b], set()).add("l")
                    elif a in right:
                        touch.setdefault(owner[b], set()).add("r")
        return touch

    def grasped(self) -> list:
        """Movable objects touched by both finger pads, in object order."""
        touch = self.pad_contacts()
        return [n for n in self.task.objects if len(touch.get(n, ())) == 2]

    def finger_width(self) -> float:
        """Mean absolute finger joint position (m): about 0.04 wide open, less as the fingers
        close (0.0208 at LIBERO's start pose)."""
        q = self.inner.sim.data.qpos
        addr = getattr(self, "_finger_addr", None)
        if addr is None:
            m = self.inner.sim.model
            addr = self._finger_addr = [m.get_joint_qpos_addr(j) for j in self.inner.robots[0].gripper.joints]
        return float(np.mean([abs(q[a]) for a in addr]))

    def destination(self, name: str) -> np.ndarray:
        """World position (3,) of a goal destination: a region's site (``basket_1_contain_region``)
        or an object's body (``plate_1``), as LIBERO's own predicate checks locate it."""
        return np.array(self.inner.object_states_dict[name].get_geom_state()["pos"], dtype=np.float64)

    def world_spec(self) -> dict:
        """The task's goal terms, objects and targets (:func:`earlywarn.collect.progress.goal_spec`;
        stored in the shard manifest's ``world``)."""
        from earlywarn.collect.progress import goal_spec
        if getattr(self, "_world_spec", None) is None:
            self._world_spec = goal_spec(self)
        return self._world_spec

    def world_state(self) -> dict:
        """One world.parquet row now: end effector, fingers, grasp/touch, object positions and
        every goal term's sat/dist/reach (:class:`earlywarn.collect.progress.WorldReader`)."""
        from earlywarn.collect.progress import WorldReader
        if getattr(self, "_world_reader", None) is None:
            self._world_reader = WorldReader(self, self.world_spec())
        return self._world_reader.read()

    def eval_predicate(self, pred: list) -> bool:
        """Truth of one BDDL predicate in the current state (the success rule's own check)."""
        return bool(self.inner._eval_predicate(list(pred)))

    def sim_state(self) -> np.ndarray:
        """Flattened MuJoCo state (for determinism / shift-invariance checks)."""
        return np.array(self._env.get_sim_state())
