"""The online-response rollouts' threshold comes from the warnings stage's table: the row of
fold ``all``, the monitor, the layer, the calibrate partition; a missing or infinite one is a
one-line error naming the file."""
import numpy as np
import pandas as pd
import pytest

from earlywarn.analysis.online import calibrated_threshold
from earlywarn.config import ConfigError


def _table(path):
    rows = []
    for fold, base in (("all", 0.0), ("task0", 100.0)):
        for kind, k in (("logistic", 1.0), ("direction", 2.0)):
            for layer in (0, 3):
                for part, shift in (("calibrate", "clean"), ("evaluate", "occlusion")):
                    theta = base + 10 * k + layer + (0.5 if part == "evaluate" else 0.0)
                    rows.append({"fold": fold, "monitor": kind, "layer": layer, "partition": part,
                                 "shift": shift, "threshold": theta})
    rows.append({"fold": "all", "monitor": "logistic", "layer": 5, "partition": "calibrate",
                 "shift": "clean", "threshold": np.nan})
    pd.DataFrame(rows).to_parquet(path)
    return path


def test_the_calibrated_row_is_read(tmp_path):
    p = _table(tmp_path / "w.parquet")
    assert calibrated_threshold(p, "logistic", 3) == 13.0
    assert calibrated_threshold(p, "direction", 0) == 20.0
    assert calibrated_threshold(p, "direction", 0, fold="task0") == 120.0


def test_missing_or_undefined_thresholds_name_the_file(tmp_path):
    p = _table(tmp_path / "w.parquet")
    with pytest.raises(ConfigError, match=r"w\.parquet.*no finite threshold for monitor logistic layer 5"):
        calibrated_threshold(p, "logistic", 5)
    with pytest.raises(ConfigError, match="no finite threshold for monitor logistic layer 7"):
        calibrated_threshold(p, "logistic", 7)
    with pytest.raises(ConfigError, match="is not a file"):
        calibrated_threshold(tmp_path / "nope.parquet", "logistic", 3)
