"""The sweep plots' axes: a log axis labels both of its ends (30 m and 300 m), not only the
1-2-5 ticks between them."""

import numpy as np
import pytest

from mole_jax._plot import pyplot
from mole_jax._sweep._plots import _plain_log_ticks, log_ticks


@pytest.mark.parametrize(
    ("lo", "hi", "expected"),
    [
        (30.0, 300.0, [30.0, 50.0, 100.0, 200.0, 300.0]),
        (1.0, 20.0, [1.0, 2.0, 5.0, 10.0, 20.0]),
        (0.002, 0.01, [0.002, 0.005, 0.01]),
        (0.0011, 0.02, [0.0011, 0.002, 0.005, 0.01, 0.02]),
        (1e-3, 1e3, [1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3]),  # decades only
    ],
)
def test_log_ticks_include_both_ends(lo, hi, expected):
    np.testing.assert_allclose(log_ticks(lo, hi), expected)


def test_log_axis_labels_its_ends():
    """Drawn, a log axis over 30-300 m shows "30" and "300" as labels, inside its view."""
    plt = pyplot()
    fig, ax = plt.subplots()
    ax.plot([30.0, 100.0, 300.0], [1.0, 2.0, 3.0], "o-")
    ax.set_xscale("log")
    _plain_log_ticks(ax.xaxis, 30.0, 300.0)
    fig.canvas.draw()
    lo, hi = ax.get_xlim()
    shown = [t.get_text() for t in ax.get_xticklabels() if lo <= t.get_position()[0] <= hi]
    plt.close(fig)
    assert shown == ["30", "50", "100", "200", "300"]
