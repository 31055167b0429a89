"""Shared test setup. The folders mirror ``src/earlywarn/`` (collect/, policies/, training/,
traces/, analysis/, paper/) plus workflow/ (the real Snakemake DAG, the report, the notebook,
the package's import graph). This directory is on ``sys.path``, so the shared helpers import as
``offline_fixtures`` (synthetic shards, a tiny study, a Snakemake runner) and ``helpers_rollout``
(a tiny real mini-VLA, a tiny rollout config, scripted motions)."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("OMP_NUM_THREADS", "1")
