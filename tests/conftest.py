"""Shared helpers: configurations built from the embedded paper example plus overrides."""

from __future__ import annotations

import pytest

from dat_runtime import config
from dat_runtime.core.params import Params


def paper(*overrides: str, allow_inadmissible: bool = False) -> Params:
    """The paper example (Sec. sim) with ``dotted.key=value`` overrides."""
    return config.resolve(config.load(None, list(overrides)), allow_inadmissible=allow_inadmissible)


# The exact, noise-free variant: no drops, no process noise, a Kalman filter that starts on the true
# reference with p(0) = 0 (so its gain is 0 and measurement noise never enters), and constant
# references (zero input), so the limit is reached to machine precision.
EXACT = (
    "network.drop_prob=0.0",
    "reference.phi=0.0",
    "reference.input={kind='zero'}",
    "init.r_hat=[1.0, 2.0, 3.0, 4.0]",
    "init.p=0.0",
)


@pytest.fixture
def paper_params() -> Params:
    return paper()
