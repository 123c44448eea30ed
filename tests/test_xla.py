import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmtjax._util.xla import materialised


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_materialised_is_the_identity(dtype):
    """The same values bit for bit (rows and columns, under jit), and the identity's
    gradient: it only changes where XLA computes an array."""
    x = np.random.default_rng(0).standard_normal((7, 3)).astype(dtype)
    x[0, 0] = np.nan
    w = np.arange(21.0, dtype=dtype).reshape(7, 3)
    f = jax.jit(lambda x: materialised(jnp.sin(x)))
    np.testing.assert_array_equal(f(x), jax.jit(jnp.sin)(x))
    np.testing.assert_array_equal(materialised(jnp.asarray(x[:, 1])), x[:, 1])
    g = jax.jit(jax.grad(lambda x: jnp.sum(materialised(x) * w)))(jnp.asarray(x))
    np.testing.assert_array_equal(g, w)
    assert f(x).dtype == dtype
