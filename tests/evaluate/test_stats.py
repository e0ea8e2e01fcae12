import pytest

from zsbr.evaluate.stats import Z_95, wilson_interval


def test_wilson_interval_closed_forms():
    # no successes: [0, z^2 / (n + z^2)]; all successes: the mirror image
    assert wilson_interval(0, 10) == (0.0, pytest.approx(Z_95**2 / (10 + Z_95**2)))
    low, high = wilson_interval(10, 10)
    assert (low, high) == (pytest.approx(10 / (10 + Z_95**2)), pytest.approx(1.0))
    # half: symmetric around 0.5
    low, high = wilson_interval(50, 100)
    assert low == pytest.approx(1 - high) and 0.40 < low < 0.41
