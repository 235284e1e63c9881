"""Tests run in float64, as rfjax requires; switched on here, never inside the library."""

import jax

jax.config.update("jax_enable_x64", True)
