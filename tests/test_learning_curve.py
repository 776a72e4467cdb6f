"""benchmarks/learning_curve.py: the projection on known numbers, and a two-size curve on a tiny build."""
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import learning_curve  # noqa: E402

from conftest import TINY_CONFIG  # noqa: E402


def test_the_projection_recovers_a_logit_linear_curve():
    a, b = -3.0, 0.5  # logit(TPR) = a + b log10(N)
    sizes = [10_000, 20_000, 40_000, 80_000]
    tprs = [1 / (1 + math.exp(-(a + b * math.log10(n)))) for n in sizes]
    fit_a, fit_b, n_75 = learning_curve.projection(sizes, tprs, 0.75)
    assert fit_a == pytest.approx(a) and fit_b == pytest.approx(b)
    assert n_75 == pytest.approx(10 ** ((math.log(3) - a) / b), rel=1e-9)  # logit(0.75) = ln 3
    # a TPR that falls with N never reaches the target; one usable point gives no line
    assert learning_curve.projection(sizes, tprs[::-1], 0.75)[2] is None
    assert learning_curve.projection(sizes, [0.0, 0.2, 1.0, None], 0.75) is None


@pytest.mark.slow  # trains two small networks
def test_a_two_size_curve_on_a_tiny_build_and_its_resume(tiny_data_dir, tmp_path, capsys):
    out = tmp_path / "curve"
    argv = ["--config", TINY_CONFIG, "--data_dir", tiny_data_dir, "--out", str(out), "--sizes", "12", "8",
            "--epochs", "1", "--figure", str(tmp_path / "curve.png")]
    assert learning_curve.main(argv) == 0
    printed = capsys.readouterr().out
    for n in (8, 12):
        assert (out / f"n{n}" / "cut_1e9" / "eval" / "metrics.json").is_file()
    rows = [line for line in printed.splitlines() if line.startswith("| 8 |") or line.startswith("| 12 |")]
    assert len(rows) == 2 and printed.index("| 8 |") < printed.index("| 12 |")  # smallest first
    assert (tmp_path / "curve.png").stat().st_size > 0
    assert learning_curve.main(argv) == 0  # done sizes are skipped
    assert "lens-fit" not in capsys.readouterr().out
