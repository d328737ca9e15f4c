"""Test configuration: float64 on (importing ripjax does it), shared fixtures."""

import numpy as np
import pytest

import ripjax


@pytest.fixture(params=sorted(ripjax.PRESETS))
def any_preset(request):
    return ripjax.preset(request.param)


@pytest.fixture
def qube2():
    """Quanser's published QUBE-Servo 2 (``qube2-courseware``): the plant the numbers of
    docs/controllers.md were measured on. The identified default ``qube2`` has its own
    tests (tests/test_identify.py)."""
    return ripjax.preset("qube2-courseware")


@pytest.fixture
def conservative(qube2):
    """qube2 without friction (used with torque input u = 0: no motor either)."""
    return qube2._replace(b_a=0.0, b_p=0.0)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def rotpen():
    return ripjax.preset("rotpen")
