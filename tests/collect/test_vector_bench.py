"""The vector-rollout benchmark (``benchmarks/vector_decode.py``) in its ``--tiny`` mode, on the CPU.

It once broke unseen (issue 43: its hand-written config lacked ``capture``, so the first worker
died with ``KeyError: 'capture'``) because nothing ran it. Here it runs as the GPU machine runs
it, smaller: the project's config, real env worker processes around the tiny OpenVLA-class
policy, two runs of N = 1 and N = 2, and its report. Timings on this machine are not checked
against targets (those live in the benchmark's own acceptance lines); what is checked is that
the harness and the vector path still fit together: every part of the between-batch profile
is measured and consistent with the env step, the requests travel through shared memory, and
two runs of the same N give the same tokens.
"""
from __future__ import annotations

import sys

import pytest

from helpers_rollout import REPO

STEP = 0.03


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(REPO / "benchmarks"))
    import vector_decode

    return vector_decode.main(["--tiny", "--envs", "1,2", "--decode", "fast", "--steps", "3", "--warmup", "2",
                               "--repeats", "2", "--step-cost", str(STEP), "--cost-mode", "sleep",
                               "--no-serial", "--no-crosscheck", "--git", "test"])


def test_the_tiny_benchmark_runs_every_n_and_reports_the_acceptance_lines(bench):
    summary, verdict, lines = bench["summary"], bench["verdict"], bench["lines"]
    assert set(summary) == {"fast/1", "fast/2"}
    assert all(v["rate"] > 0 for v in summary.values())
    assert summary["fast/1"]["ratio"] == pytest.approx(1.0)
    text = "\n".join(lines)
    assert "config: config.yaml + " in text and "capture.frames: True" in text    # the project's config
    acc = [ln for ln in lines if ln.startswith("- fast: ")]
    assert len(acc) == 3 and all(ln.endswith(")") and (" met " in ln or " not met " in ln) for ln in acc), acc
    assert set(verdict) == {"fast: ratio", "fast: gap", "fast: tokens"}


def test_two_runs_of_the_same_n_give_the_same_tokens(bench):
    assert bench["verdict"]["fast: tokens"] is True
    assert all(v["same_tokens"] for v in bench["summary"].values())


def test_the_between_batch_profile_is_measured_and_adds_up(bench):
    for key, v in bench["summary"].items():
        p = v["parts_ms"]
        assert set(p) == {"gap", "work", "env", "prepare", "encode", "pack", "transport", "unpack", "decode",
                          "reply"}, key
        assert all(x >= 0 for x in p.values()), (key, p)
        # the last worker's work beside its frontend parts holds the env step (a sleep of STEP)
        assert p["env"] >= STEP * 1e3, (key, p)
        assert p["prepare"] > 0 and p["encode"] > 0 and p["decode"] > 0, (key, p)
        # the policy waited for that work (less what overlapped its last replies); no more than
        # the work and the transport
        assert p["gap"] + p["reply"] + 5.0 >= p["work"], (key, p)
        assert p["gap"] <= p["work"] + p["transport"] + p["reply"] + 5.0, (key, p)
        assert v["gap_ms"] >= STEP * 1e3
        # after each worker's first request every request came through shared memory
        assert v["pickled"] == 0, key
