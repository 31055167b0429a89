"""Rollout step cost: where one control step's time goes, and what the render settings save.

    taskset -c 1 nice -n 5 env MUJOCO_GL=egl PYOPENGL_PLATFORM=egl OMP_NUM_THREADS=1 LP_NUM_THREADS=0 \\
        .venv/bin/python benchmarks/rollout.py [--tasks T ...] [--steps 40] [--rounds 3]

For each task, ``--rounds`` rounds, each running four configurations back to back in ONE
``LiberoEnv`` (one GL context; :meth:`~earlywarn.collect.env.LiberoEnv.configure` switches the
settings, the next hard reset applies them), so that load from other processes hits all alike:

* **full + dis**: the rollout loop (``earlywarn.collect.rollout.run_episode``) with the study's
  render settings (``env.render``, ``env.observables`` of ``config.yaml``), the committed
  mini-VLA (or the tiny test policy without it), the occlusion shift, every layer captured, the
  world-state reading (``world_state``: what the label stage's detectors read), action disagreement (``--samples`` noisy copies, one batched decode with
  the policy's own image), and the writer's per-episode save spread over the steps;
* **full**: the same without disagreement (plain ``act``);
* **bare**: ``env.step`` alone with the study's render settings, replaying the executed
  actions of the full + dis episode from the same init state;
* **bare LIBERO**: the same replay with LIBERO's own rendering (multisample 4, no culling,
  original meshes, robosuite's full observable set) -- what "today's default" rendered;
* with ``--compare-decode`` also **full + dis** and **full** with the mini-VLA's transformers
  decode (``decode="transformers"``: ``LlamaForCausalLM.forward`` per pass, the reference the
  fused decode of issue 44 is checked against, and the path before issue 32's lean decode; the
  same weights).

Every ``LiberoEnv.reset`` is timed too (warm-up included): the first of each settings switch is
a hard reset (model compiled), the others reuse the compiled model; their medians are printed.
The goals printed at the end are issue 16's (render) and issues 32/44's (policy step <= 10 ms, the
disagreement samples <= 6 ms more, full loop + disagreement <= 1.5x the bare step, on task 4).

Component times are measured by wrapping the calls the loop makes (``env.step``, the camera
render inside it, ``policy.prepare``/``act``/``act_with_samples``, ``capture.collect``,
``read_state`` + ``EventDetector.update``, ``ShardWriter.add_episode``); ``physics`` is
``env.step`` minus its render; ``disagreement`` is the batched call minus the full run's
``act``; ``other`` is the rest of the step (shift, noise draw, records). A step's time is the
mean interval between consecutive steps (resets excluded); each figure is the median over
rounds. Bare replays also give the CPU time per step (all threads of the process) and the
pixel change of the study's frames against LIBERO's (the simulator states are identical).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from helpers_rollout import tiny_policy  # noqa: E402

UPSTREAM = {"multisample": 4, "frustum_cull": False, "mesh_cell": 0.0}
PARTS = ("physics", "render", "policy", "disagreement", "capture", "world", "writer", "other")


def clocks():
    """(wall, CPU) seconds now: ``perf_counter`` and ``process_time`` (CPU of every thread of
    this process; with torch threads 1 and LP_NUM_THREADS=0 that is the calling thread's)."""
    return np.array([time.perf_counter(), time.process_time()])


class Timer:
    """Accumulated (wall, CPU) seconds per name; ``wrap(obj, attr, name)`` times every call of a
    method."""

    def __init__(self):
        self.t: dict = {}
        self.undo: list = []

    def add(self, name, dt):
        self.t[name] = self.t.get(name, 0.0) + dt

    def wrap(self, obj, attr, name):
        own = attr in vars(obj)            # module/class attribute, or set on the instance
        f = getattr(obj, attr)

        def timed(*a, **k):
            t0 = clocks()
            try:
                return f(*a, **k)
            finally:
                self.add(name, clocks() - t0)
        setattr(obj, attr, timed)
        self.undo.append((obj, attr, f, own))

    def restore(self):
        for obj, attr, f, own in reversed(self.undo):
            if own:
                setattr(obj, attr, f)
            else:
                delattr(obj, attr)
        self.undo.clear()


RESETS: list = []      # (kind, wall s, CPU s) of every reset the benchmark times


def timed_reset(env, *a, **k):
    """``env.reset`` timed (warm-up included), recorded in :data:`RESETS` as a ``hard`` (model
    compiled) or ``reused`` (compiled model reused) reset."""
    n0, t0 = env.hard_resets, clocks()
    out = env.reset(*a, **k)
    w, c = clocks() - t0
    RESETS.append(("hard" if env.hard_resets > n0 else "reused", float(w), float(c)))
    return out


def _time_render_on_reset(env, timer):
    """After every reset of ``env``, time the new sim's camera render (sim.render)."""
    reset = env.reset

    def timed(*a, **k):
        n0, t0 = env.hard_resets, clocks()
        out = reset(*a, **k)
        w, c = clocks() - t0
        RESETS.append(("hard" if env.hard_resets > n0 else "reused", float(w), float(c)))
        timer.wrap(env.inner.sim, "render", "render")
        return out
    env.reset = timed


def full_episode(env, policy, shift, writer, steps, reset_id, seed, dis):
    """One instrumented run_episode; returns per-step seconds per part, executed actions."""
    import earlywarn.collect.rollout as ro
    from earlywarn.policies.capture import ActivationCapture

    tm = Timer()
    stamps = []
    _time_render_on_reset(env, tm)
    tm.wrap(env, "step", "step")
    tm.wrap(policy, "prepare", "prepare")
    tm.wrap(policy, "act", "act")
    tm.wrap(policy, "act_with_samples", "act_with_samples")
    tm.wrap(type(shift), "__call__", "shift")
    for f in ("shift_rng", "noisy_copies", "disagreement_score"):
        tm.wrap(ro, f, "noise")
    tm.wrap(env, "world_state", "world")
    try:
        with ActivationCapture(policy.decoder_layers(), "all") as cap:
            tm.wrap(cap, "collect", "capture")
            res = ro.run_episode(env, policy, shift, cap, reset_id=reset_id, seed=seed, max_steps=steps,
                                 disagreement=dis, on_step=lambda t: stamps.append(clocks()))
    finally:
        tm.restore()
        del env.reset
    n = len(stamps)
    t0 = clocks()
    res.steps["episode_id"] = "bench"
    writer.add_episode(reset_id, res.row, res.steps, res.acts, res.world)
    t_write = clocks() - t0
    zero = np.zeros(2)
    per = {k: v / n for k, v in tm.t.items()}
    step = (stamps[-1] - stamps[0]) / (n - 1) + t_write / n
    # the first step's calls happen before the first stamp: scale the sums to the n-1 intervals
    scale = (n - 1) / n
    g = lambda k: per.get(k, zero)  # noqa: E731
    parts = {"render": g("render") * scale,
             "physics": (g("step") - g("render")) * scale,
             "policy": (g("prepare") + g("shift") + g("act")) * scale,
             "policy+dis": (g("prepare") + g("shift") + g("act_with_samples") + g("noise")) * scale,
             "capture": g("capture") * scale,
             "world": g("world") * scale,
             "writer": t_write / n, "step": step}
    executed = res.steps[[f"executed_{i}" for i in range(7)]].to_numpy(np.float64)
    return parts, executed


def bare_episode(env, actions, reset_id, seed):
    """Replay ``actions``: (wall s/step, cpu s/step, frames)."""
    timed_reset(env, reset_id, seed)
    stamps, frames = [], []
    for a in actions:
        obs, *_ = env.step(a)
        stamps.append(clocks())
        frames.append(obs["agentview_image"])
    w, c = (stamps[-1] - stamps[0]) / (len(stamps) - 1)
    return float(w), float(c), frames


SWEEP = [("LIBERO (4, no cull, original meshes, all observables)", UPSTREAM, "all"),
         ("+ study observables", UPSTREAM, None),
         ("+ multisample 0", {**UPSTREAM, "multisample": 0}, None),
         ("+ frustum cull", {"multisample": 0, "frustum_cull": True, "mesh_cell": 0.0}, None),
         ("+ mesh_cell 2 mm", {"multisample": 0, "frustum_cull": True, "mesh_cell": 0.002}, None),
         ("+ mesh_cell 4 mm", {"multisample": 0, "frustum_cull": True, "mesh_cell": 0.004}, None),
         ("+ mesh_cell 6 mm", {"multisample": 0, "frustum_cull": True, "mesh_cell": 0.006}, None)]


def sweep(a, pol):
    """Bare replays of one policy-driven action sequence per task under each setting of
    :data:`SWEEP`, interleaved in ``--rounds`` rounds: ms/step, CPU ms/step, pixels changed vs
    LIBERO's frames."""
    from earlywarn.collect.env import LiberoEnv
    from earlywarn.collect.render import RenderSettings
    from earlywarn.collect.shifts import Shift
    from earlywarn.config import load_config
    from earlywarn.policies.capture import ActivationCapture
    import earlywarn.collect.rollout as ro

    print("\nsettings one by one (bare step replaying the policy's executed actions; median of rounds):")
    print(f"{'task':>4s} {'setting':52s} {'ms/step':>8s} {'cpu ms':>7s} {'ratio':>6s} {'px changed':>10s} {'mean|d|':>8s}")
    for task in a.tasks:
        cfg = load_config(overrides={"env": {"tasks": [task], "camera_size": a.size, "max_steps": a.steps}})
        study_obs = cfg["env"]["observables"]
        res = {name: [] for name, _, _ in SWEEP}
        with LiberoEnv(cfg, task, camera_size=a.size) as env:
            with ActivationCapture(pol.decoder_layers(), "all") as cap:
                ep = ro.run_episode(env, pol, Shift("occlusion", 0.35, 7, task), cap, reset_id=0, seed=7,
                                    max_steps=a.steps)
            actions = ep.steps[[f"executed_{i}" for i in range(7)]].to_numpy(np.float64)
            for r in range(a.rounds):
                ref = None
                for name, st, ob in SWEEP:
                    env.configure(settings=RenderSettings(**st), observables=ob or study_obs)
                    w, c, frames = bare_episode(env, actions, 0, 7)
                    if ref is None:
                        ref = frames
                    d = np.stack([np.abs(x.astype(np.int16) - y.astype(np.int16)) for x, y in zip(frames, ref)])
                    res[name].append((w, c, float((d.max(-1) > 0).mean()), float(d.mean())))
        base = np.median([x[0] for x in res[SWEEP[0][0]]])
        for name, _, _ in SWEEP:
            w, c, pc, pm = (float(np.median([x[i] for x in res[name]])) for i in range(4))
            print(f"{task:4d} {name:52s} {w * 1e3:8.1f} {c * 1e3:7.1f} {w / base:5.2f}x {pc * 100:9.1f}% {pm:8.2f}")


def render_profile(a):
    """Where one agentview frame's time goes (task ``a.tasks[0]``, state after the warm-up):
    median wall and CPU ms of ``render`` + ``read_pixels`` over 30 frames, per variant."""
    import mujoco

    from earlywarn.collect.env import LiberoEnv
    from earlywarn.collect.render import RenderSettings
    from earlywarn.config import load_config

    task = a.tasks[0]
    cfg = load_config(overrides={"env": {"tasks": [task]}})
    F = mujoco.mjtRndFlag
    print(f"\nrender profile, task {task} ({ {k: os.environ.get(k, 'unset') for k in ('LP_NUM_THREADS', 'MUJOCO_GL')} }):")
    print(f"{'variant':58s} {'wall ms':>8s} {'cpu ms':>7s} {'px changed':>10s}")
    with LiberoEnv(cfg, task) as env:
        def frames(size, tweak=None, n=30):
            ctx = env.inner.sim._render_context_offscreen
            cam = env.inner.sim.model.camera_name2id("agentview")
            undo = tweak(ctx) if tweak else None
            ctx.render(size, size, camera_id=cam)
            img = ctx.read_pixels(size, size)
            w, c = [], []
            for _ in range(n):
                t0, c0 = time.perf_counter(), time.process_time()
                ctx.render(size, size, camera_id=cam)
                ctx.read_pixels(size, size)
                w.append(time.perf_counter() - t0)
                c.append(time.process_time() - c0)
            if undo:
                undo()
            return float(np.median(w)) * 1e3, float(np.median(c)) * 1e3, img

        def flag(f):
            def tweak(ctx):
                ctx.scn.flags[f] = 0
                return lambda: ctx.scn.flags.__setitem__(f, 1)
            return tweak

        def hide_visual(ctx):
            ctx.vopt.geomgroup[1] = 0
            return lambda: ctx.vopt.geomgroup.__setitem__(1, 1)

        rows = []
        for name, st in (("LIBERO (multisample 4, original meshes)", UPSTREAM),
                         ("multisample 0", {**UPSTREAM, "multisample": 0}),
                         ("multisample 0 + frustum cull", {"multisample": 0, "frustum_cull": True, "mesh_cell": 0.0}),
                         ("study (+ mesh_cell 4 mm)", {"multisample": 0, "frustum_cull": True, "mesh_cell": 0.004})):
            env.configure(settings=RenderSettings(**st))
            env.reset(0, 7)
            ref = None
            variants = [(f"{name} @128", 128, None), (f"{name} @64", 64, None)]
            if st["multisample"] == 0 and not st["frustum_cull"]:
                variants += [("  ... shadows flag off @128", 128, flag(F.mjRND_SHADOW)),
                             ("  ... reflection flag off @128", 128, flag(F.mjRND_REFLECTION)),
                             ("  ... skybox flag off @128", 128, flag(F.mjRND_SKYBOX)),
                             ("  ... haze flag off @128", 128, flag(F.mjRND_HAZE)),
                             ("  ... visual geoms (group 1) hidden @128", 128, hide_visual)]
            for vname, size, tweak in variants:
                w, c, img = frames(size, tweak)
                if size == 128 and tweak is None:
                    ref = img if ref is None else ref
                changed = "" if size != 128 or ref is None else f"{(np.abs(img.astype(int) - ref).max(-1) > 0).mean() * 100:9.1f}%"
                rows.append((vname, w, c, changed))
                print(f"{vname:58s} {w:8.1f} {c:7.1f} {changed:>10s}", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", type=int, nargs="+", default=None, help="default: config env.tasks")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--samples", type=int, default=3, help="disagreement samples")
    ap.add_argument("--size", type=int, default=128, help="agentview side (px)")
    ap.add_argument("--render-profile", action="store_true",
                    help="only: where one frame's time goes (flags, size, geometry) on the first task")
    ap.add_argument("--sweep", action="store_true",
                    help="also: bare step and pixel change of each render setting on its own")
    ap.add_argument("--compare-decode", action="store_true",
                    help="also: the full loop with the mini-VLA's transformers decode (decode='transformers', "
                         "the reference of the fused decode; same weights) in the same rounds")
    a = ap.parse_args(argv)
    if a.tasks is None:
        from earlywarn.config import load_config
        a.tasks = list(load_config()["env"]["tasks"])
    torch.set_num_threads(1)
    if a.render_profile:
        render_profile(a)
        return 0
    from earlywarn.collect.env import LiberoEnv
    from earlywarn.collect.render import RenderSettings
    from earlywarn.collect.shifts import Shift
    from earlywarn.config import REPO_ROOT, load_config
    from earlywarn.policies.minivla.policy import MiniVLA
    from earlywarn.traces.writer import ShardWriter

    committed = REPO_ROOT / "resources" / "minivla" / "policy.pt"
    pol = MiniVLA.load(committed) if committed.exists() else tiny_policy(0)
    pname = f"mini-VLA {pol.sha256[:8]}" if committed.exists() else "tiny test policy"
    ref = MiniVLA(pol.model, pol.tokenizer, pol.norm, checkpoint=pol.checkpoint, sha256=pol.sha256,
                  proprio_norm=pol.proprio_norm, decode="transformers") if a.compare_decode else None
    dis = {"enabled": True, "samples": a.samples, "sigma": 5.1}
    study = None
    out = []
    for task in a.tasks:
        cfg = load_config(overrides={"env": {"tasks": [task], "camera_size": a.size, "max_steps": a.steps}})
        study = RenderSettings.from_config(cfg["env"])
        obs_study = cfg["env"]["observables"]
        shift = Shift("occlusion", 0.35, seed=7, task=task)
        rounds = []
        with LiberoEnv(cfg, task, camera_size=a.size) as env, tempfile.TemporaryDirectory() as tmp:
            writer = ShardWriter(Path(tmp) / "out", Path(tmp) / "partial", {}, list(range(pol.n_layers)),
                                 log=lambda m: None)
            for r in range(a.rounds):
                env.configure(settings=study, observables=obs_study)
                fd, executed = full_episode(env, pol, shift, writer, a.steps, r, 7, dis)
                fn, _ = full_episode(env, pol, shift, writer, a.steps, r, 7, None)
                extra = {}
                if ref is not None:
                    extra["ref_dis"], _ = full_episode(env, ref, shift, writer, a.steps, r, 7, dis)
                    extra["ref"], _ = full_episode(env, ref, shift, writer, a.steps, r, 7, None)
                bw, bc, frames = bare_episode(env, executed, r, 7)
                info = dict(env.render_info)
                env.configure(settings=RenderSettings(**UPSTREAM), observables="all")
                uw, uc, uframes = bare_episode(env, executed, r, 7)
                d = np.stack([np.abs(x.astype(np.int16) - y.astype(np.int16)) for x, y in zip(frames, uframes)])
                rounds.append({"full_dis": fd, "full": fn, **extra, "bare": bw, "bare_cpu": bc, "lib": uw, "lib_cpu": uc,
                               "pix_mean": float(d.mean()), "pix_changed": float((d.max(-1) > 0).mean()),
                               "faces": (info.get("faces_before"), info.get("faces_after")),
                               "culling": info.get("culling")})
        med = lambda f: np.median([f(x) for x in rounds], axis=0)  # noqa: E731
        fd = {k: med(lambda x, k=k: x["full_dis"][k]) for k in rounds[0]["full_dis"]}
        fn = {k: med(lambda x, k=k: x["full"][k]) for k in rounds[0]["full"]}
        parts = {"physics": fd["physics"], "render": fd["render"], "policy": fn["policy"],
                 "disagreement": fd["policy+dis"] - fn["policy"], "capture": fd["capture"],
                 "world": fd["world"], "writer": fd["writer"]}
        parts["other"] = fd["step"] - sum(parts.values())
        ref_parts = None
        if ref is not None:
            rd = {k: med(lambda x, k=k: x["ref_dis"][k]) for k in rounds[0]["ref_dis"]}
            rn = {k: med(lambda x, k=k: x["ref"][k]) for k in rounds[0]["ref"]}
            ref_parts = {"policy": rn["policy"], "disagreement": rd["policy+dis"] - rn["policy"],
                         "step": rn["step"], "step_dis": rd["step"]}
        out.append({"task": task, "parts": parts, "step_dis": fd["step"], "step": fn["step"], "ref": ref_parts,
                    "bare": med(lambda x: x["bare"]), "bare_cpu": med(lambda x: x["bare_cpu"]),
                    "lib": med(lambda x: x["lib"]), "lib_cpu": med(lambda x: x["lib_cpu"]),
                    "pix_mean": med(lambda x: x["pix_mean"]), "pix_changed": med(lambda x: x["pix_changed"]),
                    "faces": rounds[0]["faces"], "culling": rounds[0]["culling"]})
        print(f"[task {task} done]", flush=True)

    threads = {k: os.environ.get(k, "unset") for k in ("OMP_NUM_THREADS", "LP_NUM_THREADS", "MUJOCO_GL")}
    print(f"\nrollout step cost: LIBERO-10, {a.size}px agentview, {a.steps} steps x {a.rounds} rounds per task, "
          f"occlusion 0.35, policy {pname} ({pol.n_layers} x {pol.mlp_dim} captured), torch threads 1, {threads}")
    print(f"study render settings: {study.to_dict()}, observables: study's; LIBERO's: {UPSTREAM}, all observables")
    for ci, clock in ((1, "CPU"), (0, "wall")):
        print(f"\nfractions of one full step with disagreement, {clock} time (ms/step in brackets):")
        print(f"{'task':>4s} " + " ".join(f"{p:>14s}" for p in PARTS) + f" {'step ms':>8s}")
        for o in out:
            s = o["step_dis"][ci]
            print(f"{o['task']:4d} " + " ".join(f"{o['parts'][p][ci] / s:6.2f} ({o['parts'][p][ci] * 1e3:5.1f})"
                                                for p in PARTS) + f" {s * 1e3:8.1f}")
    print("\nms/step, CPU [wall]: bare LIBERO render | bare study render | ratio | full | full+dis | full/bare | "
          "full+dis/bare | pixels changed (mean |diff|/255) | visual faces kept | culling")
    for o in out:
        r = lambda x, ci: f"{x[ci] * 1e3:6.1f}" if np.ndim(x) else f"{x * 1e3:6.1f}"  # noqa: E731
        bare, lib = np.array([o["bare"], o["bare_cpu"]]), np.array([o["lib"], o["lib_cpu"]])
        cells = []
        for num, den, ms in ((lib, None, True), (bare, None, True), (bare, lib, False), (o["step"], None, True),
                             (o["step_dis"], None, True), (o["step"], bare, False), (o["step_dis"], bare, False)):
            cells.append(f"{r(num, 1)} [{r(num, 0).strip()}]" if ms else
                         f"{num[1] / den[1]:.2f}x [{num[0] / den[0]:.2f}x]")
        print(f"task {o['task']}: " + " | ".join(cells) + f" | {o['pix_changed'] * 100:4.1f}% ({o['pix_mean']:.2f}) | "
              f"{o['faces'][1]}/{o['faces'][0]} | {o['culling']}")
    if ref is not None:
        print("\nmini-VLA decode, fused (default) vs transformers (decode='transformers', the reference), same rounds; "
              "ms/step CPU [wall]: policy (prepare + shift + act) | disagreement (extra) | full step | full + dis step")
        for o in out:
            f = lambda x: f"{x[1] * 1e3:6.1f} [{x[0] * 1e3:.1f}]"  # noqa: E731
            p, q = o["parts"], o["ref"]
            print(f"task {o['task']}: fused {f(p['policy'])} | {f(p['disagreement'])} | {f(o['step'])} | {f(o['step_dis'])}"
                  f"   transformers {f(q['policy'])} | {f(q['disagreement'])} | {f(q['step'])} | {f(q['step_dis'])}")
    if RESETS:
        print("\nresets (LiberoEnv.reset, warm-up steps included), s wall [CPU], median (n): " + "; ".join(
            f"{kind} {np.median([w for k, w, c in RESETS if k == kind]):.2f} [{np.median([c for k, w, c in RESETS if k == kind]):.2f}]"
            f" ({sum(k == kind for k, _, _ in RESETS)})" for kind in ("hard", "reused") if any(k == kind for k, _, _ in RESETS)))
    if a.sweep:
        sweep(a, pol)
    t4 = [o for o in out if o["task"] == 4]
    if t4:
        o = t4[0]
        for ci, clock in ((1, "CPU"), (0, "wall")):
            bare, lib = (o["bare_cpu"], o["lib_cpu"]) if ci else (o["bare"], o["lib"])
            g1, g2, g3 = bare / lib, o["step_dis"][ci] / bare, o["step"][ci] / bare
            print(f"\n{clock}: goal 1 (task 4): bare study step <= 0.6x LIBERO's: {g1:.2f}x "
                  f"({'met' if g1 <= 0.6 else 'NOT met'})")
            print(f"{clock}: goal 2 (task 4): full loop + disagreement <= 1.3x bare study step: {g2:.2f}x "
                  f"({'met' if g2 <= 1.3 else 'NOT met'}); without disagreement {g3:.2f}x; "
                  f"full + disagreement / bare LIBERO step {o['step_dis'][ci] / lib:.2f}x")
            pol_ms = (o["parts"]["policy"][ci] + o["parts"]["capture"][ci]) * 1e3
            dis_ms = o["parts"]["disagreement"][ci] * 1e3
            print(f"{clock}: issues 32/44 (task 4): full loop + disagreement <= 1.5x bare study step: {g2:.2f}x "
                  f"({'met' if g2 <= 1.5 else 'NOT met'}); policy step (prepare, shift, act, capture) <= 10 ms: "
                  f"{pol_ms:.1f} ms ({'met' if pol_ms <= 10 else 'NOT met'}); disagreement samples <= 6 ms more: "
                  f"{dis_ms:.1f} ms ({'met' if dis_ms <= 6 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
