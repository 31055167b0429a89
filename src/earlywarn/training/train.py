"""Behaviour cloning (+ optional DAgger) of the mini-VLA on scripted-expert demonstrations.

Rules ``train_bc`` → ``dagger_rollouts`` / ``train_dagger`` (per round) → ``train_policy``
(``results/policy/minivla/policy.pt`` + ``policy.prov.json``).

Training (``train.*`` in config.yaml):

- labels: expert actions → :class:`ActionNorm` fitted on the demo labels (q01/q99 of the arm
  dims) → 256 bins → the 7 action token ids; loss = mean next-token cross-entropy of the 7
  teacher-forced action tokens (:meth:`MiniVLAModel.forward_train`), over the 256 action ids
  (the decoder's greedy decode also takes its arg-max over those ids only);
- batches (``train.batches``): ``mixed`` (default) draws every batch from all frames, so one
  batch holds several instructions (their prompts left-padded and masked,
  :meth:`MiniVLAModel.forward_train_rows`) and every step contrasts the tasks, which matters
  where two tasks share a scene (LIBERO-10 tasks 0 and 1); ``per_instruction`` holds one
  instruction per batch (the checkpoints before 2026-12-16 evening). The batch list of every
  epoch is drawn from ``numpy.random.default_rng(SeedSequence([seed, epoch]))``;
- proprio (``train.model.proprio``, default true): the demo files' (N, 11) robot states,
  standardised by a :class:`ProprioNorm` fitted on them (stored in the checkpoint), feed the
  model's proprio token; DAgger frames record the state the same way;
- augmentation: a random translation of up to ``train.shift_px`` pixels per frame (edge
  padding, seeded from the same generator);
- AdamW, linear warm-up then cosine decay over ``train.steps`` optimiser steps;
- determinism: ``torch.manual_seed(seed)``, ``torch.use_deterministic_algorithms(True)``,
  ``torch.set_num_threads(train.threads)``; the same config, data and machine give the same
  checkpoint bytes (tested);
- DAgger (``train.dagger.rounds`` = R > 0), one rule per piece so the rollouts run in parallel
  and an interrupted round keeps what finished: rule ``dagger_rollouts`` (round r, task t,
  :func:`dagger_rollouts`) lets the checkpoint after r rounds drive the env on the fresh
  placements ``train.dagger.placements`` (LIBERO's sampler, as the demos; scenes neighbouring a
  benchmark init state are left out) while the expert labels each visited state; rule
  ``train_dagger`` (:func:`train_dagger`) continues that checkpoint on the demo frames plus every
  DAgger file so far for ``train.dagger.steps`` steps at ``train.dagger.lr``. Checkpoints:
  ``stages/bc.pt`` (BC, :func:`train_policy`), ``stages/round{r}.pt``; rule ``train_policy``
  publishes the last as ``policy.pt`` (:func:`publish_policy`).
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import asdict
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from earlywarn.training.demos import load_demos
from earlywarn.policies.minivla.policy import ActionNorm, MiniVLA, MiniVLAConfig, ProprioNorm
from earlywarn.policies.minivla.tokenizer import N_BINS, build_tokenizer

N_ACTION = 7


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_config(tcfg: dict) -> MiniVLAConfig:
    m = dict(tcfg["model"])
    m["enc_channels"] = tuple(m["enc_channels"])
    return MiniVLAConfig(**m)


def _batches(groups: dict, batch: int, rng: np.random.Generator, mixed: bool = False) -> list:
    """One epoch: every frame once, in random order; ``mixed``: batches drawn from all frames,
    else batches of a single instruction."""
    if mixed:
        idx = np.concatenate([groups[k] for k in sorted(groups)])
        idx = idx[rng.permutation(len(idx))]
        return [idx[i:i + batch] for i in range(0, len(idx), batch)]
    out = []
    for key in sorted(groups):
        idx = groups[key][rng.permutation(len(groups[key]))]
        out += [idx[i:i + batch] for i in range(0, len(idx), batch)]
    order = rng.permutation(len(out))
    return [out[i] for i in order]


def _augment(images: np.ndarray, shift: int, rng: np.random.Generator) -> np.ndarray:
    """Random translation by up to ``shift`` px per frame (edge padding). (B, S, S, 3) uint8."""
    if shift <= 0:
        return images
    B, S = images.shape[0], images.shape[1]
    pad = np.pad(images, ((0, 0), (shift, shift), (shift, shift), (0, 0)), mode="edge")
    dx = rng.integers(0, 2 * shift + 1, B)
    dy = rng.integers(0, 2 * shift + 1, B)
    return np.stack([pad[b, dy[b]:dy[b] + S, dx[b]:dx[b] + S] for b in range(B)])


class Trainer:
    """Holds the policy, the optimiser and the data set of one training run."""

    def __init__(self, cfg: dict, demo_paths: Sequence[str], progress: bool = True,
                 init_from: Optional[str | Path] = None, stream: tuple = ()):
        """``init_from``: a checkpoint whose weights the model starts from (a DAgger round);
        ``stream``: extra keys of the batch-order seed ``SeedSequence([seed, *stream, epoch])``."""
        tcfg = cfg["train"]
        self.cfg, self.tcfg, self.progress = cfg, tcfg, progress
        self.seed = int(tcfg["seed"])
        torch.manual_seed(self.seed)
        torch.use_deterministic_algorithms(True)
        torch.set_num_threads(int(tcfg["threads"]))
        data = load_demos(demo_paths, only_success=bool(tcfg["only_success"]))
        if len(data["actions"]) == 0:
            raise ValueError("train: the demonstrations hold no frames (train.only_success drops them all?)")
        self.tokenizer = build_tokenizer()
        self.policy = MiniVLA.build_untrained(self.seed, model_config(tcfg), self.tokenizer)
        self.policy.norm = ActionNorm.fit(data["actions"])
        self.use_proprio = bool(self.policy.model.cfg.proprio)
        if self.use_proprio:
            if data["proprio"] is None:
                raise ValueError("train.model.proprio is true but the demo files hold no 'proprio' "
                                 "array (recorded before it existed): rerun rule demos")
            self.policy.proprio_norm = ProprioNorm.fit(data["proprio"])
            self.proprio = self.policy.proprio_norm.normalize(data["proprio"])
        else:
            self.proprio = np.zeros((len(data["actions"]), 0), np.float32)
        self.images = data["images"]
        self.instructions = list(data["instructions"])
        self.labels = self._bins(data["actions"])
        self.token_weight = np.ones(self.labels.shape, np.float32)   # (N, 7): which tokens train
        if init_from is not None:
            prev = MiniVLA.load(init_from)
            if asdict(prev.model.cfg) != asdict(self.policy.model.cfg):
                raise ValueError(f"train: {init_from} has another architecture than train.model")
            same = np.allclose(prev.norm.q01, self.policy.norm.q01) and np.allclose(prev.norm.q99, self.policy.norm.q99)
            if not same:
                raise ValueError(f"train: {init_from} was trained on other demonstrations (its action norm differs)")
            self.policy.model.load_state_dict(prev.model.state_dict())
        self.stream = tuple(int(k) for k in stream)
        self.model = self.policy.model
        decay = [p for n, p in self.model.named_parameters() if p.ndim >= 2]
        other = [p for n, p in self.model.named_parameters() if p.ndim < 2]
        self.opt = torch.optim.AdamW([{"params": decay, "weight_decay": float(tcfg["weight_decay"])},
                                      {"params": other, "weight_decay": 0.0}], lr=float(tcfg["lr"]))
        self.step = 0
        self.epoch = 0
        self.history: list = []
        self._prompt = {}

    def _bins(self, actions: np.ndarray) -> np.ndarray:
        """(N, 7) env actions → (N, 7) int64 bin indices (0..255)."""
        from earlywarn.policies.minivla.tokenizer import action_to_bins
        return action_to_bins(self.policy.norm.normalize(actions))

    def add_frames(self, images: np.ndarray, actions: np.ndarray, instructions: list,
                   proprio: Optional[np.ndarray] = None, train_gripper: bool = True) -> None:
        """Append frames: (n, S, S, 3) uint8 images, (n, 7) expert actions, n instructions and,
        for a proprio model, the (n, 11) raw robot states. ``train_gripper=False``: the frames'
        gripper token carries no loss (only their 6 arm tokens train)."""
        w = np.ones((len(actions), N_ACTION), np.float32)
        if not train_gripper:
            w[:, 6] = 0.0
        self.token_weight = np.concatenate([self.token_weight, w])
        if self.use_proprio:
            self.proprio = np.concatenate([self.proprio, self.policy.proprio_norm.normalize(proprio)])
        else:
            self.proprio = np.concatenate([self.proprio, np.zeros((len(actions), 0), np.float32)])
        self.images = np.concatenate([self.images, images])
        self.labels = np.concatenate([self.labels, self._bins(actions)])
        self.instructions += list(instructions)

    def _prompt_ids(self, instr: str) -> torch.Tensor:
        if instr not in self._prompt:
            self._prompt[instr] = torch.tensor(self.tokenizer.prompt_ids(instr), dtype=torch.long)
        return self._prompt[instr]

    def lr_at(self, step: int, total: int) -> float:
        base, warm = float(self.tcfg["lr"]), int(self.tcfg["warmup"])
        if step < warm:
            return base * (step + 1) / warm
        t = (step - warm) / max(1, total - warm)
        return base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))

    def train_steps(self, n_steps: int, total: Optional[int] = None, desc: str = "train",
                    lr: Optional[float] = None) -> None:
        """Run ``n_steps`` optimiser steps (epochs restart as needed); ``lr``: a constant rate
        instead of the warm-up + cosine schedule over ``total`` steps."""
        total = total or n_steps
        groups: dict = {}
        for i, s in enumerate(self.instructions):
            groups.setdefault(s, []).append(i)
        groups = {k: np.asarray(v) for k, v in groups.items()}
        V = self.model.cfg.vocab_size
        off = V - N_BINS
        shift = int(self.tcfg["shift_px"])
        bar = None
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=n_steps, desc=desc, unit="step")
        self.model.train()
        done = 0
        while done < n_steps:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, *self.stream, self.epoch]))
            for idx in _batches(groups, int(self.tcfg["batch"]), rng, mixed=self.tcfg["batches"] == "mixed"):
                if done >= n_steps:
                    break
                for g in self.opt.param_groups:
                    g["lr"] = self.lr_at(self.step, total) if lr is None else lr
                img = torch.from_numpy(_augment(self.images[idx], shift, rng))
                bins = torch.from_numpy(self.labels[idx])
                prop = torch.from_numpy(self.proprio[idx]) if self.use_proprio else None
                instr = {self.instructions[i] for i in idx}
                if len(instr) == 1:
                    prompt = self._prompt_ids(self.instructions[idx[0]])[None].expand(len(idx), -1)
                    logits = self.model.forward_train(img, prompt, bins + off, prop)[..., off:]
                else:
                    prompts = [self._prompt_ids(self.instructions[i])[None] for i in idx]
                    logits = self.model.forward_train_rows(img, prompts, bins + off, prop)[..., off:]
                w = self.token_weight[idx]
                if w.min() == 1.0:
                    loss = torch.nn.functional.cross_entropy(logits.reshape(-1, N_BINS), bins.reshape(-1))
                else:
                    ce = torch.nn.functional.cross_entropy(logits.reshape(-1, N_BINS), bins.reshape(-1),
                                                           reduction="none")
                    wt = torch.from_numpy(w.reshape(-1))
                    loss = (ce * wt).sum() / wt.sum()
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1.0)
                self.opt.step()
                self.step += 1
                done += 1
                lv = float(loss.detach())
                self.history.append(lv)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{lv:.3f}", epoch=self.epoch)
            else:
                self.epoch += 1
                continue
            break
        if bar is not None:
            bar.close()
        self.model.eval()


def dagger_rollouts(cfg: dict, ckpt: str | Path, task: int, round_i: int, out: str | Path,
                    progress: bool = True) -> dict:
    """One DAgger round's rollouts of one task: the checkpoint ``ckpt`` drives the env on the
    fresh placements ``train.dagger.placements`` (LIBERO's sampler, as the demos; a scene
    neighbouring a benchmark init state is left out), the expert labels every visited state.

    Writes ``out`` (npz): ``images`` (n, S, S, 3) uint8 as the policy saw them, ``actions``
    (n, 7) the expert's labels, ``proprio`` (n, 11) the raw robot states, ``episode`` (n,) the
    placement seed of each frame, ``instruction``, ``task``, ``round``, ``reset`` / ``success``
    per rolled-out scene, ``skipped`` (the placement seeds left out). Returns the summary."""
    from earlywarn.collect.env import IMAGE_KEY, LiberoEnv
    from earlywarn.training.expert import ScriptedExpert
    from earlywarn.policies.minivla.policy import prepare_image, proprio_from_obs
    from earlywarn.collect.placement import PlacementError, benchmark_spacing, check_fresh

    dcfg = cfg["train"]["dagger"]
    torch.set_num_threads(1)
    policy = MiniVLA.load(ckpt)
    size = policy.model.cfg.image_size
    a, b = (int(v) for v in dcfg["placements"])
    imgs, acts, props, eps = [], [], [], []
    resets, succ, skipped = [], [], []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=b - a, desc=f"dagger {round_i} task {task}", unit="ep")
    with LiberoEnv(cfg, task, placement="fresh") as env:
        spacing = benchmark_spacing(env.init_states, env.nq)
        ex = None
        for r in range(a, b):
            obs = env.reset(r, int(dcfg["seed"]) + round_i)
            try:
                check_fresh(env.placement_state, env.init_states, env.nq,
                            where=f"dagger: task {task} placement seed {r}", spacing=spacing)
            except PlacementError:
                skipped.append(r)
                if bar is not None:
                    bar.update(1)
                continue
            ex = ScriptedExpert(env.inner, task) if ex is None else ex
            ex.reset(env.inner)
            ok = False
            for _ in range(int(dcfg["max_steps"])):
                im = prepare_image(obs[IMAGE_KEY], size)
                props.append(proprio_from_obs(obs))       # recorded whatever the model reads
                state = policy.state_from_obs(obs)        # what the rollout stage passes
                imgs.append(im)
                acts.append(ex.act(obs))
                eps.append(r)
                obs, _, _, _ = env.step(policy.act(im, env.task.instruction, state))
                if env.check_success():
                    ok = True
                    break
            resets.append(r)
            succ.append(ok)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(successes=int(sum(succ)))
        instruction = env.task.instruction
    if bar is not None:
        bar.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp.npz")
    np.savez(tmp, images=np.stack(imgs) if imgs else np.zeros((0, size, size, 3), np.uint8),
             actions=np.asarray(acts, np.float32).reshape(-1, N_ACTION),
             proprio=np.asarray(props, np.float32).reshape(len(props), -1),
             episode=np.asarray(eps, np.int64), instruction=np.asarray(instruction),
             task=np.asarray(int(task)), round=np.asarray(int(round_i)),
             reset=np.asarray(resets, np.int64), success=np.asarray(succ, bool),
             skipped=np.asarray(skipped, np.int64), checkpoint_sha256=np.asarray(policy.sha256))
    tmp.replace(out)
    return {"round": int(round_i), "task": int(task), "episodes": len(resets), "skipped": len(skipped),
            "successes": int(sum(succ)), "frames": len(acts)}


def first_frames(episode: np.ndarray, n: Optional[int]) -> np.ndarray:
    """Boolean mask of the frames among the first ``n`` of their episode (``episode`` holds each
    frame's episode id, frames of an episode in order); ``n=None`` keeps every frame."""
    episode = np.asarray(episode)
    if n is None:
        return np.ones(len(episode), bool)
    _, start, which = np.unique(episode, return_index=True, return_inverse=True)
    return (np.arange(len(episode)) - start[which.reshape(-1)]) < int(n)


def load_dagger(paths: Sequence[str | Path], first: Optional[int] = None) -> dict:
    """Concatenate DAgger rollout files → images, actions, proprio, instructions per frame,
    keeping only the first ``first`` frames of each episode when given
    (``train.dagger.train_frames``)."""
    imgs, acts, props, instr = [], [], [], []
    for p in paths:
        with np.load(p) as z:
            keep = first_frames(z["episode"], first)
            n = int(keep.sum())
            imgs.append(z["images"][keep])
            acts.append(z["actions"][keep])
            props.append(z["proprio"][keep].astype(np.float64))
            instr += [str(z["instruction"])] * n
    return {"images": np.concatenate(imgs), "actions": np.concatenate(acts).astype(np.float64),
            "proprio": np.concatenate(props), "instructions": instr}


def _write(trainer: "Trainer", cfg: dict, inputs: Sequence[str], out, prov_out, rule: str, t0: float,
           more: Optional[dict] = None) -> dict:
    """Save the trainer's checkpoint (+ its provenance record); returns the summary."""
    from earlywarn import provenance
    from earlywarn.config import subset

    extra = {"train_config": subset(cfg, ["train", "demos", "env.tasks", "env.camera_size", "env.render"]),
             "demo_sha256": {Path(p).name: _sha256(p) for p in inputs},
             "steps": trainer.step, "final_loss": trainer.history[-1] if trainer.history else None}
    sha = trainer.policy.save(out, extra=extra)
    summary = {"sha256": sha, "steps": trainer.step, "frames": int(len(trainer.labels)),
               "loss_first": trainer.history[0], "loss_last_50": float(np.mean(trainer.history[-50:])),
               **(more or {}), "wall_s": round(time.time() - t0, 1),
               "n_params": int(sum(p.numel() for p in trainer.model.parameters()))}
    if prov_out is not None:
        rec = provenance.collect(config_subset=extra["train_config"], inputs=list(inputs), rule=rule,
                                 extra={"output": str(out), "output_sha256": sha, "seed": int(cfg["train"]["seed"]),
                                        "torch_threads": int(cfg["train"]["threads"]), "summary": summary,
                                        "loss_every_50": trainer.history[::50]})
        provenance.write_json(prov_out, rec)
    return summary


def train_policy(cfg: dict, demo_paths: Sequence[str], out: str | Path, prov_out: str | Path | None = None,
                 progress: bool = True) -> dict:
    """Behaviour cloning: train from the demo files and write the checkpoint (+ provenance).
    Returns a summary. (DAgger rounds continue from it: :func:`train_dagger`.)"""
    t0 = time.time()
    demo_paths = [str(p) for p in demo_paths]
    trainer = Trainer(cfg, demo_paths, progress=progress)
    trainer.train_steps(int(cfg["train"]["steps"]), desc="train bc")
    return _write(trainer, cfg, demo_paths, out, prov_out, "train_bc", t0)


def train_dagger(cfg: dict, prev_ckpt: str | Path, demo_paths: Sequence[str], dagger_paths: Sequence[str],
                 round_i: int, out: str | Path, prov_out: str | Path | None = None, progress: bool = True) -> dict:
    """DAgger round ``round_i``'s training: the checkpoint ``prev_ckpt`` (the one that drove the
    round's rollouts) continues on the demo frames plus every DAgger file so far (the first
    ``train.dagger.train_frames`` frames of each episode, when set), for
    ``train.dagger.steps`` steps at the constant rate ``train.dagger.lr`` (a fresh AdamW).
    The action and proprio normalisers stay those of the demos (checked against ``prev_ckpt``)."""
    t0 = time.time()
    demo_paths, dagger_paths = [str(p) for p in demo_paths], [str(p) for p in dagger_paths]
    trainer = Trainer(cfg, demo_paths, progress=progress, init_from=prev_ckpt, stream=(100 + int(round_i),))
    dcfg = cfg["train"]["dagger"]
    d = load_dagger(dagger_paths, dcfg.get("train_frames"))
    trainer.add_frames(d["images"], d["actions"], d["instructions"], d["proprio"],
                       train_gripper=dcfg["gripper_labels"] == "expert")
    trainer.train_steps(int(dcfg["steps"]), desc=f"train dagger {round_i}", lr=float(dcfg["lr"]))
    return _write(trainer, cfg, demo_paths + dagger_paths + [str(prev_ckpt)], out, prov_out, "train_dagger", t0,
                  {"round": int(round_i), "dagger_frames": int(len(d["actions"]))})


def publish_policy(ckpt: str | Path, prov: str | Path, out: str | Path, prov_out: str | Path) -> str:
    """Copy the last stage's checkpoint to ``out`` and its provenance record to ``prov_out``
    (naming the stage file it came from). Returns the sha256."""
    import json

    from earlywarn import provenance

    raw = Path(ckpt).read_bytes()
    sha = hashlib.sha256(raw).hexdigest()
    rec = json.loads(Path(prov).read_text())
    if rec.get("output_sha256") != sha:
        raise ValueError(f"train_policy: {ckpt} does not match its provenance {prov} (sha256)")
    rec.update(output=str(out), stage_checkpoint=str(ckpt))
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(raw)
    tmp.replace(out)
    provenance.write_json(prov_out, rec)
    return sha


def main(argv=None) -> int:
    import argparse
    import json
    from earlywarn.config import load_config

    ap = argparse.ArgumentParser(description="train the mini-VLA on demo files")
    ap.add_argument("--config", default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--prov", default=None)
    ap.add_argument("demos", nargs="+")
    a = ap.parse_args(argv)
    print(json.dumps(train_policy(load_config(a.config), a.demos, a.out, a.prov)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
