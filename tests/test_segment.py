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


def _otsu_brute(v, bins=256):
    """Otsu by its definition: over the histogram's bin centres, the split that maximises
    the between-class variance w0 w1 (mu0 - mu1)^2, the classes' weights and means computed
    directly from the binned values."""
    counts, edges = np.histogram(v, bins=bins, range=(v.min(), v.max()))
    centres = (edges[:-1] + edges[1:]) / 2
    best, arg = -1.0, None
    for k in range(bins - 1):
        lo, hi = counts[:k + 1], counts[k + 1:]
        if lo.sum() == 0 or hi.sum() == 0:
            continue
        mu0 = (lo * centres[:k + 1]).sum() / lo.sum()
        mu1 = (hi * centres[k + 1:]).sum() / hi.sum()
        between = lo.sum() * hi.sum() * (mu0 - mu1) ** 2
        if between > best:
            best, arg = between, centres[k]
    return arg


def test_threshold_otsu_percentile_and_numbers():
    rng = np.random.default_rng(3)
    v = np.concatenate([rng.normal(0.2, 0.05, 4000), rng.normal(0.8, 0.1, 2000)])
    t = dmtjax.threshold(v.reshape(60, 100), "otsu")
    assert t == pytest.approx(_otsu_brute(v), rel=1e-12)
    assert 0.35 < t < 0.65  # between the two modes
    assert dmtjax.threshold(v, "60%") == np.percentile(v, 60)
    assert dmtjax.threshold(v, " 100% ") == v.max()
    assert dmtjax.threshold(v, 0.3) == 0.3
    assert dmtjax.threshold(np.full(10, 2.5), "otsu") == 2.5


@pytest.mark.parametrize("spec, values, msg", [
    ("120%", np.ones(3), "percentile between"), ("median", np.ones(3), "'otsu'"),
    (np.inf, np.ones(3), "finite"), ("otsu", np.array([1.0, np.nan]), "NaN"),
    ("50%", np.array([]), "at least one")])
def test_threshold_refuses(spec, values, msg):
    with pytest.raises(ValueError, match=msg):
        dmtjax.threshold(values, spec)
