import jax

# Accuracy is tested in float64; dmtjax itself never turns this on globally.
jax.config.update("jax_enable_x64", True)
