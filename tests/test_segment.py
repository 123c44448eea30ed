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
        (dict(t_in=1j), "t_in must be a finite number"),
        (dict(t_in=0.5, t_out="0.1"), "t_out must be a finite number"),
    ],
)
def test_bad_thresholds(kw, msg):
    with pytest.raises(ValueError, match=msg):
        dmtjax.segment(np.zeros(3), **kw)


def test_nan_density():
    with pytest.raises(ValueError, match="NaN"):
        dmtjax.segment(np.array([0.0, np.nan]), 0.5)


def test_the_number_decides_not_its_dtype():
    # A float32 0.7 is 0.699999988: below 0.7, whatever dtype it comes in (issue 15).
    assert dmtjax.segment(np.float32([0.7]), 0.7)[0] == 0
    assert dmtjax.segment(np.float16([0.1]), 0.1)[0] == 0  # 0.0999756
    assert dmtjax.segment(np.float32([0.3]), 0.5, 0.3)[0] == -1  # 0.300000012 > t_out
    assert dmtjax.segment(np.float32([0.1]), 0.05, t_max=0.1)[0] == 0  # above t_max
    # Against the same values in float64, at exact ties and between representable values.
    rng = np.random.default_rng(0)
    for dtype in (np.float16, np.float32):
        d = rng.standard_normal(200).astype(dtype)
        wide = d.astype(np.float64)
        for t in np.r_[wide[:5], wide[:5] + 1e-9, wide[:5] - 1e-9, 1e6, -1e6]:
            for kw in (dict(t_in=t), dict(t_in=t + 0.5, t_out=t), dict(t_in=t - 0.5, t_max=t)):
                np.testing.assert_array_equal(dmtjax.segment(d, **kw),
                                              dmtjax.segment(wide, **kw), err_msg=f"{dtype} {kw}")
