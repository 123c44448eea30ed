import numpy as np
import pytest

import dmtjax


def test_labels_follow_the_thresholds():
    d = np.array([0.0, 0.2, 0.5, 0.7, 1.0, 1.5])
    np.testing.assert_array_equal(dmtjax.segment(d, 0.7), [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(dmtjax.segment(d, 0.7, 0.2), [0, 0, -1, 1, 1, 1])
    np.testing.assert_array_equal(dmtjax.segment(d, 0.7, 0.2, t_max=1.0), [0, 0, -1, 1, 1, 0])
    assert dmtjax.segment(d, 0.7).dtype == np.int8


def test_equal_thresholds_put_the_tie_inside():
    assert dmtjax.segment(np.array([0.5]), 0.5, 0.5)[0] == 1


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(t_in=0.5, t_out=0.6), "t_out"),
        (dict(t_in=0.5, t_max=0.4), "t_max"),
        (dict(t_in=float("nan")), "t_in"),
    ],
)
def test_bad_thresholds(kw, msg):
    with pytest.raises(ValueError, match=msg):
        dmtjax.segment(np.zeros(3), **kw)


def test_nan_density():
    with pytest.raises(ValueError, match="NaN"):
        dmtjax.segment(np.array([0.0, np.nan]), 0.5)
