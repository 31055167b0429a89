"""Vector rollout: N environment worker processes feed ONE policy process, which decodes all
their observations as one batch per step (``rollout.envs: N``; issue 16).

::

    worker w (spawned process, owns one env)          policy process (run_shard's process)
    ─────────────────────────────────────────          ───────────────────────────────────────
    run_episode(env, RemotePolicy, shift, ...)         each round, in worker order 0..N-1:
      img   = frontend.prepare(obs[...])  (+ shift)      take one message from every live worker:
      state = frontend.state_from_obs(obs)                 "ready"/"episode" → hand out the next
      [row = frontend.encode(img, instr, state)]             reset of the shard (or "stop")
      RemotePolicy.act(img, instr, state):                 "act" / "act_batch" → a request
        row's arrays → w's request segment (shm)
        small message ── pipe ──────────────────►       policy.act_envs(all "act" rows, capture)
      ◄── action ── pipe; captured row: reply block[w]    policy.act_envs(all "act_batch" rows)
      capture.collect(out=acts[t])  (the row sent)        rows → reply block, actions → pipes
      env.step(action), world state, records
    [sink(reset, EpisodeResult): its files written here]
    → ("episode", reset, EpisodeResult)

Each worker runs the serial path's own :func:`earlywarn.collect.rollout.run_episode` unchanged;
only its policy and capture are proxies (:class:`RemotePolicy`, :class:`RemoteCapture`) whose
calls go to the policy process. The policy process batches the rows of one round through
:meth:`Policy.act_envs <earlywarn.policies.base.Policy.act_envs>` (each row its own image,
instruction and state; minivla and openvla decode them in one batch) with the activation
capture split back per row. The images and states are made in the workers
(:meth:`Policy.frontend`), and, where the frontend has an ``encode_fn`` (openvla: centre crop
+ processor), the model inputs too (decoded by :meth:`Policy.act_encoded`), so the per-env CPU
work is spread over the worker processes and the policy process only decodes.

Between batches the pipes carry small messages only: a request's arrays of at least
:data:`SHM_MIN_BYTES` travel through the worker's request segment (shared memory the policy
process makes after the worker's first request, which travels pickled), the captured rows
through one reply block (row ``w`` for worker ``w``); a ``sink`` (``run_shard``:
:class:`earlywarn.collect.job.EpisodeSink`) writes each finished episode in its worker, so its
activations never cross a pipe. Workers start with :data:`WORKER_THREAD_VARS` at 1 (N workers
each with a BLAS pool as wide as the machine made the wait between batches grow ~45 ms per
environment on a 16-core H100 box, ``benchmarks/results/vector_decode.md``).
:attr:`VectorRollout.stats` ``.profile`` times every part of that path per batch.

Determinism. A round takes exactly one request from every live worker, in worker order, and
the next reset of the shard goes to whichever worker asks first in that order; so which rows
share a batch is a function of the episodes themselves (their lengths), never of timing. For a
fixed N two runs give identical tokens, actions and shard bytes. Batching may change float bits
of the activations against the serial path (a row's matmul runs in a batch of B rows), and in
bf16 on a GPU near-tied greedy tokens too (5 of 8 rows kept their single-row tokens in a batch
of 8 on an H100), so N is part of the shard's config subset and fingerprint
(:func:`earlywarn.collect.job.shard_config`) whenever it is not 1, and the offline
:class:`~earlywarn.traces.traceset.TraceSet` refuses shards of different N. A resumed shard
(``results/rollouts/.partial``) batches its remaining
episodes differently from an uninterrupted run, so with N > 1 its activations may differ in
float rounding from an uninterrupted run's (the serial path, N = 1, stays byte-identical).

:class:`StandInEnv` stands in for :class:`earlywarn.collect.env.LiberoEnv` where LIBERO's scenes
cannot run (the GPU benchmark ``benchmarks/vector_decode.py``, fast tests): same interface, a
configurable step cost (sleep or busy CPU), random camera images that depend on the executed
actions.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator, Mapping, Optional

import numpy as np

from earlywarn.policies.base import Frontend, Policy

log = logging.getLogger("earlywarn.collect.vector")


# ---------------------------------------------------------------------------------------
# transport: the large arrays of a message travel through shared memory
# ---------------------------------------------------------------------------------------
#: arrays of at least this many bytes travel through shared memory, smaller ones in the pickle
SHM_MIN_BYTES = 1 << 14
_ALIGN = 64


@dataclass(frozen=True)
class _Ref:
    """Where :func:`_pack` put one array in a shared-memory segment."""

    offset: int
    shape: tuple
    dtype: str


def _walk(obj, leaf):
    """``obj`` (nested dicts, lists and tuples) with ``leaf`` applied to every other value."""
    if isinstance(obj, dict):
        return {k: _walk(v, leaf) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_walk(v, leaf) for v in obj]
    if type(obj) is tuple:
        return tuple(_walk(v, leaf) for v in obj)
    return leaf(obj)


def _big(x) -> bool:
    return isinstance(x, np.ndarray) and x.nbytes >= SHM_MIN_BYTES and not x.dtype.hasobject


def _nbytes(obj) -> int:
    """Bytes :func:`_pack` needs for ``obj``'s large arrays (each aligned to 64 bytes)."""
    total = [0]

    def leaf(x):
        if _big(x):
            total[0] += -(-x.nbytes // _ALIGN) * _ALIGN
        return x
    _walk(obj, leaf)
    return total[0]


def _pack(obj, arena: np.ndarray):
    """``obj`` with every large array copied into ``arena`` (uint8, a shared-memory segment)
    and replaced by its :class:`_Ref`; the caller checked ``_nbytes(obj) <= arena.size``."""
    pos = [0]

    def leaf(x):
        if not _big(x):
            return x
        x = np.ascontiguousarray(x)
        off = pos[0]
        arena[off:off + x.nbytes].view(x.dtype).reshape(x.shape)[...] = x
        pos[0] = off + -(-x.nbytes // _ALIGN) * _ALIGN
        return _Ref(off, tuple(x.shape), x.dtype.str)
    return _walk(obj, leaf)


def _unpack(obj, arena: np.ndarray):
    """The arrays of a :func:`_pack` ed ``obj`` as views into ``arena`` (valid until the sender
    packs its next message: the worker waits for the reply first)."""
    def leaf(x):
        if not isinstance(x, _Ref):
            return x
        dt = np.dtype(x.dtype)
        n = int(np.prod(x.shape, dtype=np.int64)) * dt.itemsize
        return arena[x.offset:x.offset + n].view(dt).reshape(x.shape)
    return _walk(obj, leaf)


def _shm(name: Optional[str] = None, size: int = 0):
    """A created (``size`` bytes) or attached (``name``) segment and a uint8 array over it."""
    from multiprocessing import shared_memory

    seg = shared_memory.SharedMemory(name=name, create=name is None, size=max(int(size), 1) if name is None else 0)
    return seg, np.ndarray((seg.size,), dtype=np.uint8, buffer=seg.buf)


def _release(seg, unlink: bool) -> None:
    try:
        seg.close()
    except BufferError:          # a view into it is still alive: the mapping goes with it
        pass
    if unlink:
        try:
            seg.unlink()
        except FileNotFoundError:
            pass


#: thread-count variables set to 1 in the env workers unless the environment sets them: one
#: worker is one process on one core, and N workers each running a BLAS (numpy's lanczos
#: resize) or OpenMP pool as wide as the machine oversubscribe its cores
WORKER_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


# ---------------------------------------------------------------------------------------
# worker side: proxies of the policy and the capture
# ---------------------------------------------------------------------------------------
class RemoteCapture:
    """Stands in for an entered :class:`~earlywarn.policies.capture.ActivationCapture` inside a
    worker: ``collect`` returns the (n_layers, d) float16 row the policy process captured for
    this worker's last policy call (for ``act_batch``: of its first image, as ``collect``
    after a batched call reads batch element 0), read from this worker's row of the shared
    reply block."""

    def __init__(self, layers, d: int):
        self.layers = list(layers)
        self.d = int(d)
        self.row: Optional[np.ndarray] = None

    def reset(self) -> None:
        self.row = None

    def collect(self, out: np.ndarray | None = None) -> np.ndarray:
        if self.row is None:
            raise RuntimeError("capture: no policy call since reset() (vector worker)")
        if out is not None:
            out[...] = self.row
            return out
        return self.row.copy()


class RemotePolicy(Policy):
    """The policy as a worker sees it: ``prepare`` / ``state_from_obs`` run here (the
    policy's :class:`~earlywarn.policies.base.Frontend`), ``act`` / ``act_batch`` are requests
    to the policy process over ``conn``, answered once per round.

    A request's large arrays (the encoded pixels, images) go through this worker's request
    segment (shared memory, made by the policy process after the worker's first request, which
    travels pickled), the captured row comes back in the worker's row of the reply block
    ``reply_row``; the pipe carries only small messages. Each request also carries this
    worker's timings since the last reply (``work_s``: env step, world state, records and the
    next image; ``prepare_s``, ``encode_s``, ``pack_s``: the parts spent in the frontend and in
    packing the request; ``t_sent``: ``time.perf_counter()`` at the send, on Linux the same
    monotonic clock in every process), which :class:`VectorStats` keeps per batch."""

    def __init__(self, conn, frontend: Frontend, capture: RemoteCapture, reply_row: Optional[np.ndarray] = None):
        self.conn, self.fe, self.capture = conn, frontend, capture
        self.reply_row = reply_row
        self.policy_id = frontend.policy_id
        self.image_size = frontend.image_size
        self.uses_state = frontend.uses_state
        self._seg, self._arena = None, None          # the request segment (after the first reply)
        self._t_reply = None
        self._prepare_s = 0.0

    def close(self) -> None:
        if self._seg is not None:
            self._arena = None
            _release(self._seg, unlink=False)
            self._seg = None

    def prepare(self, raw):
        t = time.perf_counter()
        out = self.fe.prepare(raw)
        self._prepare_s += time.perf_counter() - t
        return out

    def state_from_obs(self, obs):
        return self.fe.state_from_obs(obs)

    def _call(self, kind, images, instruction, state):
        """One request of ``len(images)`` rows; with the frontend's ``encode_fn`` the rows are
        the encoded model inputs (openvla: crop + processor run here, not in the policy)."""
        t0 = time.perf_counter()
        if self.fe.encode_fn is not None:
            rows = [{"encoded": self.fe.encode_fn(im, instruction, state)} for im in images]
        else:
            rows = [{"image": np.ascontiguousarray(im), "instruction": instruction, "state": state}
                    for im in images]
        t1 = time.perf_counter()
        shm = self._arena is not None and _nbytes(rows) <= self._arena.size
        if shm:
            rows = _pack(rows, self._arena)
        t2 = time.perf_counter()
        info = {"shm": shm, "work_s": None if self._t_reply is None else t2 - self._t_reply,
                "prepare_s": self._prepare_s, "encode_s": t1 - t0, "pack_s": t2 - t1, "t_sent": t2}
        self.conn.send((kind, rows, info))
        reply = self.conn.recv()
        self._t_reply = time.perf_counter()
        self._prepare_s = 0.0
        if reply[0] != "ok":
            raise RuntimeError(f"vector: the policy process answered {reply[0]!r}: {reply[1:]}")
        name = reply[2].get("arena")
        if name is not None:                # a (larger) request segment from the policy process
            self.close()
            self._seg, self._arena = _shm(name)
        self.capture.row = self.reply_row
        return reply[1]

    def reset(self) -> None:
        self._t_reply = None                # the first request of an episode follows env.reset
        self._prepare_s = 0.0

    def act(self, image, instruction, state=None):
        return self._call("act", [image], instruction, state)[0]

    def act_batch(self, images, instruction, state=None):
        return self._call("act_batch", list(images), instruction, state)

    def decoder_layers(self):
        raise RuntimeError("vector: the policy's layers live in the policy process")

    @property
    def n_layers(self) -> int:
        return len(self.capture.layers)

    @property
    def mlp_dim(self) -> int:
        return self.capture.d


def _worker_main(conn, spec: dict) -> None:
    """Entry point of one environment worker process (spawned)."""
    from earlywarn.collect.rollout import RolloutError, run_episode

    env = pol = reply = None
    w = spec["worker"]
    try:
        try:
            import torch
            torch.set_num_threads(1)
        except ImportError:  # pragma: no cover - torch is a project dependency
            pass
        from earlywarn.collect.rollout import online
        from earlywarn.collect.shifts import Shift

        cfg = spec["cfg"]
        env = spec["env_factory"](cfg, spec["task"])
        sh = Shift(**spec["shift"])
        warnings = None
        if online(cfg):        # (the offline half is imported only when warnings run live)
            from earlywarn.analysis.online import OnlineWarnings
            warnings = OnlineWarnings.from_config(cfg, spec["layers"])
        cap = RemoteCapture(spec["layers"], spec["d"])
        reply, block = _shm(spec["reply"])
        L, d = len(cap.layers), cap.d
        row = block[w * L * d * 2:(w + 1) * L * d * 2].view(np.float16).reshape(L, d)
        pol = RemotePolicy(conn, spec["frontend"], cap, row)
        sink = spec.get("sink")
        from earlywarn.collect.rollout import task_info
        conn.send(("ready", task_info(env)))
        while True:
            msg = conn.recv()
            if msg[0] != "reset":
                break
            r = int(msg[1])
            res = run_episode(env, pol, sh, cap, reset_id=r, seed=spec["seed"], max_steps=spec["max_steps"],
                              disagreement=spec["disagreement"], warnings=warnings,
                              frames=bool(cfg["capture"].get("frames")), shift_name=spec["shift_name"])
            if sink is not None:           # the episode's files are written here, not sent
                sink(r, res)
                res.acts, res.frames = None, None
            conn.send(("episode", r, res))
    except RolloutError as err:
        _send_error(conn, str(err))
    except BaseException as err:  # one line for the policy process; never a silent death
        _send_error(conn, f"rollout: env worker {w}: {type(err).__name__}: {err}")
    finally:
        if env is not None:
            try:
                env.close()
            except Exception:
                pass
        if pol is not None:
            pol.close()
            pol.reply_row = cap.row = None
        if reply is not None:
            row = block = None
            _release(reply, unlink=False)
        conn.close()


def _send_error(conn, msg: str) -> None:
    try:
        conn.send(("error", msg))
    except (OSError, EOFError, BrokenPipeError):
        pass


# ---------------------------------------------------------------------------------------
# policy side
# ---------------------------------------------------------------------------------------
@dataclass
class VectorStats:
    """What the policy process did: per served batch ``(kind, rows, t_start, t_end)`` (wall
    clock, ``time.perf_counter``); ``env_steps`` = rows of ``act`` batches (one per env step).

    ``profile`` holds one dict per served batch (same order as ``batches``), the path between
    batches in parts, in seconds:

    * ``gap_s``: from the end of the previous batch (its replies sent) to the last request of
      this one in: what the policy process waited (None for the first batch);
    * ``work_s``, ``prepare_s``, ``encode_s``, ``pack_s``: of the worker that sent its request
      last, the time from its reply to this request (env step, world state, records, the next
      image), and the parts of it in ``prepare`` (rotation, JPEG, resize), in the frontend's
      ``encode`` (openvla: centre crop + processor), in packing the request, and ``env_s``,
      the rest (env step, world state, records; None when every request of the batch follows
      an env reset);
    * ``transport_s``: from that worker's send to the last request in (the pipe, unpickling,
      the policy process's loop over the workers);
    * ``unpack_s``: the requests' shared-memory views made; ``decode_s``: the policy's batched
      call (inputs to the device, vision, decode, capture split, actions); ``reply_s``: the
      captured rows written to the reply block and the replies sent;
    * ``pickled``: requests of this batch that travelled pickled (a worker's first request, or
      one larger than its segment).
    """

    batches: list = field(default_factory=list)
    profile: list = field(default_factory=list)
    env_steps: int = 0
    t_start: float = 0.0

    def rate(self, skip: int = 0) -> float:
        """Env steps per second over the ``act`` batches after the first ``skip`` (from the end
        of batch ``skip - 1`` to the end of the last one; ``skip = 0``: from ``t_start``)."""
        acts = [b for b in self.batches if b[0] == "act"]
        if len(acts) <= skip:
            return float("nan")
        t0 = self.t_start if skip == 0 else acts[skip - 1][3]
        steps = sum(b[1] for b in acts[skip:])
        return steps / max(acts[-1][3] - t0, 1e-12)


class VectorRollout:
    """Iterate ``(reset_id, EpisodeResult)`` of ``resets`` collected by ``n_envs`` worker
    processes around one batched policy (see the module docstring).

    Parameters
    ----------
    cfg : validated config (``env``, ``capture``, ``disagreement``, ``warnings`` are read; the
        workers get it).
    policy : a built :class:`~earlywarn.policies.base.Policy` with ``frontend()`` and
        ``act_envs`` (minivla, openvla).
    shift : the shard's :class:`~earlywarn.collect.shifts.Shift` (rebuilt in each worker).
    capture : an entered :class:`~earlywarn.policies.capture.ActivationCapture` on the policy.
    task, seed : the shard's task id and collection seed.
    resets : init states to run, handed out in this order.
    n_envs : worker processes (at most ``len(resets)`` are started).
    shift_name : name recorded in the episode rows.
    env_factory : ``(cfg, task) -> env`` run in each worker, picklable (default
        :class:`earlywarn.collect.env.LiberoEnv`; :class:`StandInEnv` for benchmarks).
    on_step : called with the number of env steps after each ``act`` batch (progress).
    on_batch : called as ``on_batch(kind, workers, actions, acts)`` after each served batch.
    sink : picklable ``sink(reset_id, EpisodeResult)`` run in the worker when an episode ends
        (``run_shard``: stamp the episode id and write the episode's files); the result then
        travels back without its ``acts`` and ``frames`` (None), so an episode's activations
        (n_steps x n_layers x d float16: ~0.2 GB for 300 steps of a 7B model's 32 layers) never
        cross the pipe. None: the whole result comes back.

    Workers start with :data:`WORKER_THREAD_VARS` set to 1 where the environment leaves them
    unset. After iteration, ``task_info`` holds the first worker's
    :func:`earlywarn.collect.rollout.task_info` and ``stats`` a :class:`VectorStats`. Any
    worker error ends all workers and raises :class:`~earlywarn.collect.rollout.RolloutError`
    with its one line.
    """

    def __init__(self, cfg: Mapping, policy: Policy, shift, capture, *, task: int, seed: int, resets,
                 n_envs: int, shift_name: Optional[str] = None, env_factory: Optional[Callable] = None,
                 on_step: Optional[Callable] = None, on_batch: Optional[Callable] = None,
                 sink: Optional[Callable] = None):
        if int(n_envs) < 1:
            raise ValueError(f"rollout.envs = {n_envs} must be >= 1")
        self.cfg, self.policy, self.shift, self.capture = cfg, policy, shift, capture
        self.task, self.seed = int(task), int(seed)
        self.resets = [int(r) for r in resets]
        self.n_envs = int(n_envs)
        self.shift_name = shift_name or shift.name
        if env_factory is None:
            from earlywarn.collect.env import LiberoEnv
            env_factory = LiberoEnv
        self.env_factory = env_factory
        self.on_step, self.on_batch, self.sink = on_step, on_batch, sink
        self.task_info: Optional[dict] = None
        self.stats = VectorStats()

    def _spec(self, w: int, reply: str) -> dict:
        sh = self.shift
        return {"worker": w, "cfg": dict(self.cfg), "task": self.task, "seed": self.seed,
                "shift": {"name": sh.name, "strength": sh.strength, "seed": sh.seed, "task": sh.task,
                          "resample": sh.resample},
                "shift_name": self.shift_name, "max_steps": int(self.cfg["env"]["max_steps"]),
                "disagreement": self.cfg.get("disagreement"), "layers": list(self.capture.layers),
                "d": int(self.capture.d), "frontend": self.policy.frontend(), "env_factory": self.env_factory,
                "reply": reply, "sink": self.sink}

    def __iter__(self) -> Iterator:
        import multiprocessing as mp
        import os

        from earlywarn.collect.rollout import RolloutError

        queue = list(self.resets)
        n = min(self.n_envs, len(queue))
        if n == 0:
            return
        ctx = mp.get_context("spawn")
        procs, conns = [], []
        L, d = len(self.capture.layers), int(self.capture.d)
        reply_seg, reply_arena = _shm(size=n * L * d * 2)      # row w: worker w's captured row
        self._reply = reply_arena[:n * L * d * 2].view(np.float16).reshape(n, L, d)
        self._req = [None] * n                                  # (segment, arena) per worker
        try:
            saved = {k: os.environ.get(k) for k in WORKER_THREAD_VARS}
            try:
                for k, v in saved.items():
                    if v is None:
                        os.environ[k] = "1"
                for w in range(n):
                    parent, child = ctx.Pipe(duplex=True)
                    p = ctx.Process(target=_worker_main, args=(child, self._spec(w, reply_seg.name)), daemon=True,
                                    name=f"earlywarn-env-{w}")
                    p.start()
                    child.close()
                    procs.append(p)
                    conns.append(parent)
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
            live = list(range(n))
            self.stats.t_start = time.perf_counter()
            while live:
                requests, arrived = [], []
                for w in list(live):
                    while True:
                        msg = self._recv(w, conns[w], procs[w], RolloutError)
                        kind = msg[0]
                        if kind == "error":
                            raise RolloutError(msg[1])
                        if kind in ("ready", "episode"):
                            if kind == "ready":
                                if self.task_info is None:
                                    self.task_info = msg[1]
                            else:
                                yield msg[1], msg[2]
                            if queue:
                                conns[w].send(("reset", queue.pop(0)))
                                continue
                            conns[w].send(("stop",))
                            live.remove(w)
                            break
                        if kind not in ("act", "act_batch"):
                            raise RolloutError(f"rollout: env worker {w} sent an unknown message {kind!r}")
                        requests.append((w, msg))
                        arrived.append(time.perf_counter())
                        break
                self._serve(requests, arrived, conns)
                requests = None            # (drops the views into the request segments)
        finally:
            for c in conns:
                try:
                    c.close()
                except OSError:
                    pass
            for p in procs:
                p.join(timeout=10)
                if p.is_alive():
                    p.terminate()
                    p.join(timeout=5)
            self._reply = None
            reply_arena = None
            _release(reply_seg, unlink=True)
            for r in self._req:
                if r is not None:
                    _release(r[0], unlink=True)
            self._req = [None] * n

    @staticmethod
    def _recv(w, conn, proc, err_cls):
        try:
            return conn.recv()
        except (EOFError, OSError):
            proc.join(timeout=5)
            raise err_cls(f"rollout: env worker {w} died (exit code {proc.exitcode})") from None

    def _rows(self, w: int, msg) -> tuple[list, Optional[str]]:
        """The rows of worker ``w``'s request (views into its segment, or as pickled) and the
        name of a new, larger segment for it when this request travelled pickled."""
        rows, info = msg[1], msg[2]
        if info.get("shm"):
            return _unpack(rows, self._req[w][1]), None
        need = _nbytes(rows)
        if need == 0 or (self._req[w] is not None and need <= self._req[w][1].size):
            return rows, None
        if self._req[w] is not None:          # the worker attaches the new one before its next request
            _release(self._req[w][0], unlink=True)
        self._req[w] = _shm(size=need)
        return rows, self._req[w][0].name

    def _serve(self, requests, arrived, conns) -> None:
        """One batched ``act_envs`` for the round's ``act`` rows, one for its ``act_batch`` rows
        (each worker's images in order), replies in worker order; the round's parts go to
        :attr:`stats` ``.profile``."""
        t_prev = self.stats.batches[-1][3] if self.stats.batches else None
        t_in = max(arrived) if arrived else time.perf_counter()
        for kind in ("act", "act_batch"):
            sel = [i for i, (_, m) in enumerate(requests) if m[0] == kind]
            if not sel:
                continue
            reqs = [requests[i] for i in sel]
            t0 = time.perf_counter()
            unpacked = [self._rows(w, m) for w, m in reqs]
            counts = [len(r) for r, _ in unpacked]
            rows = [r for rs, _ in unpacked for r in rs]
            names = [nm for _, nm in unpacked]
            t1 = time.perf_counter()
            if "encoded" in rows[0]:
                actions, acts = self.policy.act_encoded([r["encoded"] for r in rows], capture=self.capture)
            else:
                actions, acts = self.policy.act_envs(np.stack([r["image"] for r in rows]),
                                                     [r["instruction"] for r in rows],
                                                     [r["state"] for r in rows], capture=self.capture)
            rows = unpacked = None
            t2 = time.perf_counter()
            start = np.cumsum([0] + counts)
            ws = [w for w, _ in reqs]
            if acts is not None:
                self._reply[ws] = acts[start[:-1]]
            for k, (w, _) in enumerate(reqs):
                conns[w].send(("ok", actions[start[k]:start[k + 1]], {"arena": names[k]}))
            t3 = time.perf_counter()
            self.stats.batches.append((kind, int(start[-1]), t0, t3))
            self.stats.profile.append(self._profile(kind, reqs, [arrived[i] for i in sel], t_prev, t_in,
                                                    t0, t1, t2, t3))
            if kind == "act":
                self.stats.env_steps += int(start[-1])
                if self.on_step:
                    self.on_step(int(start[-1]))
            if self.on_batch:
                self.on_batch(kind, ws, actions, acts)
            t_prev = t_in = t3

    @staticmethod
    def _profile(kind, reqs, arrived, t_prev, t_in, t0, t1, t2, t3) -> dict:
        infos = [m[2] for _, m in reqs]
        known = [i for i, x in enumerate(infos) if x.get("work_s") is not None]
        last = max(known, key=lambda i: infos[i]["t_sent"]) if known else None
        pick = infos[last] if last is not None else {}
        return {"kind": kind, "rows": len(reqs), "gap_s": None if t_prev is None else t_in - t_prev,
                "work_s": pick.get("work_s"),
                "env_s": None if last is None else pick["work_s"] - pick["prepare_s"] - pick["encode_s"] - pick["pack_s"],
                "prepare_s": pick.get("prepare_s"),
                "encode_s": pick.get("encode_s"), "pack_s": pick.get("pack_s"),
                "transport_s": None if last is None else max(arrived) - pick["t_sent"],
                "unpack_s": t1 - t0, "decode_s": t2 - t1, "reply_s": t3 - t2,
                "pickled": sum(not x.get("shm") for x in infos)}


# ---------------------------------------------------------------------------------------
# a stand-in environment
# ---------------------------------------------------------------------------------------
#: instructions of LIBERO-10 tasks 0-4, for the stand-in's task ids
STANDIN_INSTRUCTIONS = (
    "put both the alphabet soup and the tomato sauce in the basket",
    "put both the cream cheese box and the butter in the basket",
    "turn on the stove and put the moka pot on it",
    "put the black bowl in the bottom drawer of the cabinet and close it",
    "put the white mug on the left plate and put the yellow and white mug on the right plate",
)


class StandInEnv:
    """A stand-in for :class:`earlywarn.collect.env.LiberoEnv` with LIBERO's interface (what
    ``run_episode`` and the detectors read) and a configurable cost per step, for machines
    without LIBERO's scenes (the GPU benchmark) and fast tests.

    Parameters
    ----------
    cfg : validated config (``env.camera_size``, ``env.num_steps_wait`` are read).
    task_id : task; its instruction is ``STANDIN_INSTRUCTIONS[task_id % 5]``.
    step_cost : seconds each ``step`` (and each warm-up step) costs (LIBERO's rendered step:
        ~0.1 s on a CPU, ``docs/rollout.md``).
    cost_mode : ``spin`` (busy CPU, as software rendering) or ``sleep``.
    reset_cost : seconds a ``reset`` costs before the warm-up steps.
    success_every : episodes of odd reset ids succeed after ``3 + (7 * reset_id) % success_every``
        steps (episodes of different lengths); 0: no episode ends early.

    Dynamics: the end effector moves 0.02 m per unit of the action's first three dims; the
    camera image (``camera_size`` square, uint8) is a background colour plus noise, both drawn
    from (seed, task, reset, t), and a bright square where the end effector is, so the images
    change from step to step and depend on the actions executed. One target object
    (``block_1``) and one distractor, never grasped.
    """

    def __init__(self, cfg: Mapping, task_id: int, step_cost: float = 0.1, cost_mode: str = "spin",
                 reset_cost: float = 0.0, success_every: int = 0):
        from earlywarn.collect.env import TaskInfo

        if cost_mode not in ("spin", "sleep"):
            raise ValueError(f"StandInEnv: cost_mode = {cost_mode!r} is not allowed (allowed values: spin, sleep)")
        ecfg = cfg["env"]
        self.task_id = int(task_id)
        self.camera_size = int(ecfg["camera_size"])
        self.num_steps_wait = int(ecfg["num_steps_wait"])
        self.step_cost, self.cost_mode, self.reset_cost = float(step_cost), cost_mode, float(reset_cost)
        self.success_every = int(success_every)
        goal = [["on", "block_1", "plate_1_region"]]
        self.task = TaskInfo(suite="standin", task_id=self.task_id, name=f"standin_task{self.task_id}",
                             instruction=STANDIN_INSTRUCTIONS[self.task_id % len(STANDIN_INSTRUCTIONS)],
                             bddl_file="", goal=goal, objects=["block_1", "bowl_1"], fixtures=["table"],
                             regions=["plate_1_region"], targets=["block_1"],
                             goal_regions={"block_1": ["plate_1_region"]}, n_init_states=50)
        self._closed = False

    def __enter__(self) -> "StandInEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._closed = True

    def _spend(self, seconds: float) -> None:
        if seconds <= 0:
            return
        if self.cost_mode == "sleep":
            time.sleep(seconds)
            return
        end = time.perf_counter() + seconds
        x = 0.0
        while time.perf_counter() < end:
            for i in range(200):
                x += i * 1e-9

    def _obs(self) -> dict:
        S = self.camera_size
        rng = np.random.default_rng([self.seed, self.task_id, self.reset_id, self.t])
        img = (rng.integers(0, 40, (S, S, 3)) + rng.integers(0, 216, 3)).astype(np.uint8)
        c = np.clip(((self.eef[:2] + 0.5) * S).astype(int), 0, S - 1)
        h = max(S // 16, 1)
        img[max(c[1] - h, 0):c[1] + h, max(c[0] - h, 0):c[0] + h] = (255, 220, 40)
        return {"agentview_image": img[::-1, ::-1].copy(), "robot0_eef_pos": self.eef.copy(),
                "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
                "robot0_gripper_qpos": np.array([0.02, -0.02]) * (1.0 - self.grip) / 2}

    def reset(self, reset_id: int, seed: int, warmup: bool = True) -> dict:
        if self._closed:
            raise RuntimeError("env: used after close()")
        self.reset_id, self.seed, self.t = int(reset_id), int(seed), 0
        rng = np.random.default_rng([int(seed), self.task_id, int(reset_id)])
        self.eef = np.array([0.0, 0.0, 0.9]) + rng.normal(0, 0.05, 3)
        self.objects = {"block_1": rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.85],
                        "bowl_1": rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.85]}
        self.grip = -1.0
        self._spend(self.reset_cost)
        obs = self._obs()
        if warmup:
            for _ in range(self.num_steps_wait):
                self._spend(self.step_cost)
        return obs

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,):
            raise ValueError(f"env: action has shape {a.shape}, expected (7,)")
        self._spend(self.step_cost)
        self.eef = self.eef + 0.02 * np.clip(a[:3], -1, 1)
        self.grip = float(np.sign(a[6]) or -1.0)
        self.t += 1
        done = bool(self.success_every and self.reset_id % 2 == 1
                    and self.t >= 3 + (7 * self.reset_id) % self.success_every)
        return self._obs(), float(done), done, {}

    # -- privileged state (the trace's world state) ---------------------------------------
    def object_positions(self) -> dict:
        return {k: v.copy() for k, v in self.objects.items()}

    def eef_pos(self) -> np.ndarray:
        return self.eef.copy()

    def pad_contacts(self) -> dict:
        return {}

    def grasped(self) -> list:
        return []

    def world_spec(self) -> dict:
        """The stand-in's goal: one placement term (the block onto the plate region)."""
        return {"objects": list(self.task.objects), "targets": ["block_1"],
                "terms": [{"i": 0, "pred": list(self.task.goal[0]), "kind": "on", "object": "block_1",
                           "dest": "plate_1_region", "unit": "m"}]}

    def world_state(self) -> dict:
        from earlywarn.collect.progress import read_world
        return read_world(self, self.world_spec())

    def finger_width(self) -> float:
        return float(0.02 * (1.0 - self.grip) / 2)

    def destination(self, name: str) -> np.ndarray:
        return np.array([0.3, 0.3, 0.9])          # the stand-in's one goal destination

    def eval_predicate(self, pred) -> bool:
        return False

    def check_success(self) -> bool:
        return False


def standin_factory(step_cost: float = 0.1, cost_mode: str = "spin", reset_cost: float = 0.0,
                    success_every: int = 0) -> Callable:
    """A picklable ``env_factory`` building :class:`StandInEnv` with these settings."""
    import functools

    return functools.partial(StandInEnv, step_cost=step_cost, cost_mode=cost_mode, reset_cost=reset_cost,
                             success_every=success_every)


def n_envs(cfg: Mapping) -> int:
    """``rollout.envs`` of a validated config (1 when the section is absent)."""
    return int((cfg.get("rollout") or {}).get("envs", 1))

