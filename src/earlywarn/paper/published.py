"""Published numbers set beside ours (data, with their source).

``ACTPROBE_TABLE1``: ActProbe (arXiv 2606.08508), Table 1, early-detection ROC-AUC × 100, seen /
unseen tasks, as published (mean over their 3 seeds, their own splits of their rollouts; the
π0.5 + RoboCasa column is over 24 single-stage tasks, of which the released data hold 18). None
is reported there beside a clock or the task's failure rate. ``READS`` says what each method's
detector reads (SAFE's: the policy's hidden states; ActProbe's: action-space features).
"""
from __future__ import annotations

SOURCE = "ActProbe (arXiv 2606.08508), Table 1"
#: {benchmark: {method: (seen, unseen)}} early-detection ROC-AUC x 100; None = not reported
ACTPROBE_TABLE1 = {
    "pi0_libero": {"Cosine kNN": (68.9, 57.2), "LogpZO": (73.1, 58.3), "STAC-Single": (65.3, 65.2),
                   "SAFE-LSTM": (78.2, 59.2), "SAFE-MLP": (77.3, 58.9), "ActProbe": (80.1, 71.4)},
    "openvla_libero": {"Cosine kNN": (72.1, 42.0), "LogpZO": (57.7, 52.6), "STAC-Single": None,
                       "SAFE-LSTM": (75.7, 55.9), "SAFE-MLP": (80.9, 67.9), "ActProbe": (76.3, 73.8)},
    "groot_robocasa": {"Cosine kNN": (65.5, 70.3), "LogpZO": (68.6, 65.5), "STAC-Single": (73.6, 73.8),
                       "SAFE-LSTM": (70.9, 61.3), "SAFE-MLP": (74.2, 61.5), "ActProbe": (77.4, 76.3)},
    "pi05_robocasa": {"Cosine kNN": (56.3, 44.4), "LogpZO": (70.7, 67.2), "STAC-Single": (62.3, 66.0),
                      "SAFE-LSTM": (74.9, 73.1), "SAFE-MLP": (73.7, 71.0), "ActProbe": (70.0, 73.8)},
}
READS = {"SAFE-LSTM": "hidden states", "SAFE-MLP": "hidden states", "ActProbe": "action features"}


def published(benchmark: str | None) -> dict:
    """{method: (seen, unseen) as fractions} of ``benchmark``'s column (empty for None); a name
    the table does not have is a ValueError naming the columns."""
    if benchmark is None:
        return {}
    if benchmark not in ACTPROBE_TABLE1:
        raise ValueError(f"paper: published = {benchmark!r} is not a column of {SOURCE} "
                         f"(allowed values: {', '.join(ACTPROBE_TABLE1)})")
    return {m: (v[0] / 100, v[1] / 100) for m, v in ACTPROBE_TABLE1[benchmark].items() if v is not None}
