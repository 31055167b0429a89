"""Behaviour cloning (+ optional DAgger) of the mini-VLA on scripted-expert demonstrations.

Rule ``train_policy`` → ``results/policy/minivla/policy.pt`` + ``policy.prov.json``.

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
- DAgger (``train.dagger.rounds`` > 0): after BC, the policy drives the env on
  fresh placements ``train.dagger.placements`` of every task (LIBERO's sampler, as the demos;
  scenes neighbouring a benchmark init state are left out), the expert labels each visited state, those frames
  join the data set, and training continues for ``train.dagger.steps`` steps per round.
"""
from __future__ import annotations

import hashlib
import math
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

    def __init__(self, cfg: dict, demo_paths: Sequence[str], progress: bool = True):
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
                   proprio: Optional[np.ndarray] = None) -> None:
        """Append frames: (n, S, S, 3) uint8 images, (n, 7) expert actions, n instructions and,
        for a proprio model, the (n, 11) raw robot states."""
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

    def train_steps(self, n_steps: int, total: Optional[int] = None, desc: str = "train") -> None:
        """Run ``n_steps`` optimiser steps (epochs restart as needed)."""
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
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch]))
            for idx in _batches(groups, int(self.tcfg["batch"]), rng, mixed=self.tcfg["batches"] == "mixed"):
                if done >= n_steps:
                    break
                for g in self.opt.param_groups:
                    g["lr"] = self.lr_at(self.step, total)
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
                loss = torch.nn.functional.cross_entropy(logits.reshape(-1, N_BINS), bins.reshape(-1))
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


def dagger_round(trainer: Trainer, cfg: dict, tasks: Sequence[int], round_i: int) -> dict:
    """The policy acts; the expert labels every visited state. Returns the round's summary."""
    from earlywarn.collect.env import IMAGE_KEY, LiberoEnv
    from earlywarn.training.expert import ScriptedExpert
    from earlywarn.policies.minivla.policy import prepare_image, proprio_from_obs
    from earlywarn.collect.placement import PlacementError, benchmark_spacing, check_fresh

    dcfg = cfg["train"]["dagger"]
    size = trainer.model.cfg.image_size
    a, b = dcfg["placements"]
    imgs, acts, instr, props = [], [], [], []
    succ = n = skipped = 0
    bar = None
    if trainer.progress:
        from tqdm import tqdm
        bar = tqdm(total=len(tasks) * (int(b) - int(a)), desc=f"dagger {round_i} rollouts", unit="ep")
    for task in tasks:
        with LiberoEnv(cfg, task, placement="fresh") as env:
            spacing = benchmark_spacing(env.init_states, env.nq)
            ex = None
            for r in range(int(a), int(b)):
                obs = env.reset(r, int(dcfg["seed"]) + round_i)
                try:
                    check_fresh(env.placement_state, env.init_states, env.nq,
                                where=f"dagger: task {task} placement seed {r}", spacing=spacing)
                except PlacementError:
                    skipped += 1
                    if bar is not None:
                        bar.update(1)
                    continue
                ex = ScriptedExpert(env.inner, task) if ex is None else ex
                ex.reset(env.inner)
                for _ in range(int(dcfg["max_steps"])):
                    im = prepare_image(obs[IMAGE_KEY], size)
                    props.append(proprio_from_obs(obs))     # recorded whatever the model reads
                    state = trainer.policy.state_from_obs(obs)   # what the rollout stage passes
                    imgs.append(im)
                    acts.append(ex.act(obs))
                    instr.append(env.task.instruction)
                    obs, _, _, _ = env.step(trainer.policy.act(im, env.task.instruction, state))
                    if env.check_success():
                        succ += 1
                        break
                n += 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(task=task, successes=succ)
    if bar is not None:
        bar.close()
    trainer.add_frames(np.stack(imgs), np.asarray(acts), instr, np.asarray(props, np.float64))
    return {"round": round_i, "episodes": n, "skipped": skipped, "successes": succ, "frames": len(acts)}


def train_policy(cfg: dict, demo_paths: Sequence[str], out: str | Path, prov_out: str | Path | None = None,
                 progress: bool = True) -> dict:
    """Train from the demo files and write the checkpoint (+ provenance). Returns a summary."""
    from earlywarn import provenance
    from earlywarn.config import subset

    t0 = time.time()
    tcfg = cfg["train"]
    demo_paths = [str(p) for p in demo_paths]
    trainer = Trainer(cfg, demo_paths, progress=progress)
    n_bc = int(tcfg["steps"])
    trainer.train_steps(n_bc, desc="train bc")
    rounds = []
    tasks = list(cfg["env"]["tasks"])
    for r in range(int(tcfg["dagger"]["rounds"])):
        rounds.append(dagger_round(trainer, cfg, tasks, r))
        trainer.train_steps(int(tcfg["dagger"]["steps"]), desc=f"train dagger {r}")
    extra = {"train_config": subset(cfg, ["train", "demos", "env.tasks", "env.camera_size", "env.render"]),
             "demo_sha256": {Path(p).name: _sha256(p) for p in demo_paths},
             "steps": trainer.step, "final_loss": trainer.history[-1] if trainer.history else None}
    sha = trainer.policy.save(out, extra=extra)
    summary = {"sha256": sha, "steps": trainer.step, "frames": int(len(trainer.labels)),
               "loss_first": trainer.history[0], "loss_last_50": float(np.mean(trainer.history[-50:])),
               "dagger": rounds, "wall_s": round(time.time() - t0, 1),
               "n_params": int(sum(p.numel() for p in trainer.model.parameters()))}
    if prov_out is not None:
        rec = provenance.collect(config_subset=extra["train_config"], inputs=demo_paths,
                                 rule="train_policy",
                                 extra={"output": str(out), "output_sha256": sha, "seed": int(tcfg["seed"]),
                                        "torch_threads": int(tcfg["threads"]), "summary": summary,
                                        "loss_every_50": trainer.history[::50]})
        provenance.write_json(prov_out, rec)
    return summary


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
