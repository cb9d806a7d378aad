"""Shared fixtures. `x64` runs a test with float64 everywhere (load scenes inside the test)."""

import jax
import pytest


@pytest.fixture
def x64():
    previous = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)
