"""Shared fixtures: the shipped body space (loaded once), a mask renderer, the shipped networks."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

# A shared 2-core machine: no deadlines; in CI the same examples every run.
settings.register_profile("dev", deadline=None, max_examples=60)
settings.register_profile(
    "ci", deadline=None, max_examples=60, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("thorough", deadline=None, max_examples=2000)  # by hand: HYPOTHESIS_PROFILE=thorough
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))


def pytest_configure(config: pytest.Config) -> None:
    # Any warning attributed to our own code is an error (pyproject lists the
    # common categories; this catches the rest, e.g. UserWarning). Added last,
    # so it takes precedence over the ini entries.
    for module in ("shapemask_studio", "training"):
        config.addinivalue_line("filterwarnings", rf"error::Warning:{module}(\..*)?$")


@pytest.fixture(scope="session")
def body_space():
    """The shipped ``resources/body_space.npz`` as a :class:`BodySpace`."""
    from shapemask_studio.core.body_space import BodySpace

    return BodySpace.load()


@pytest.fixture(scope="session")
def renderer(body_space):
    """A :class:`MaskRenderer` for the body space's topology."""
    from shapemask_studio.core.masks import MaskRenderer

    return MaskRenderer(body_space.faces, body_space.parts, body_space.part_names)


@pytest.fixture(scope="session")
def sampled_bodies(body_space):
    """(4, N, 3) float32: three bodies drawn from the body space (fixed seed), then the mean."""
    coeffs = body_space.sample(3, np.random.default_rng(20261213))
    return np.concatenate([body_space.to_vertices(coeffs), body_space.mean[None]], axis=0)


@pytest.fixture(scope="session")
def trained_predictor():
    """The shipped networks (:meth:`Predictor.load`); the test is skipped where they do not load."""
    from shapemask_studio.core.errors import ShapeMaskError
    from shapemask_studio.core.inference import Predictor

    try:
        return Predictor.load()
    except ShapeMaskError as exc:
        pytest.skip(f"no trained weights: {exc}")


@pytest.fixture
def rng():
    return np.random.default_rng(0)
