"""Shared fixtures.  float64 and strict dtype promotion are set here, explicitly."""

import jax
import numpy as np
import pytest

import ehs_jax as ej

ej.enable_x64()
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(scope="session")
def model():
    return ej.PlantParams()


@pytest.fixture(scope="session")
def gains():
    return ej.ARCGains()


@pytest.fixture(scope="session")
def bounds():
    return ej.Bounds()


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)
