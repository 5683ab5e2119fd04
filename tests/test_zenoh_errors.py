"""The one Zenoh error mapper (transport/zenoh_errors.py): a ZError becomes the project's error."""

from __future__ import annotations

import pytest
import zenoh

from dat_runtime.errors import ConfigError, TransportError
from dat_runtime.transport.zenoh_errors import session_gone, undeclare, zenoh_errors
from dat_runtime.transport.zenoh_transport import ZenohTransport, make_config


def test_a_zenoh_error_becomes_the_error_named_with_its_context() -> None:
    with pytest.raises(ConfigError, match=r"^zenoh config no/such/key: .*unknown key") as info:
        with zenoh_errors(ConfigError, "zenoh config no/such/key"):
            zenoh.Config().insert_json5("no/such/key", "1")
    assert info.value.__cause__ is None and info.value.__suppress_context__


def test_other_errors_pass_through_unchanged() -> None:
    with pytest.raises(KeyError):
        with zenoh_errors(TransportError, "x"):
            raise KeyError("k")
    with pytest.raises(KeyError):
        with session_gone():
            raise KeyError("k")


def test_session_gone_drops_a_zenoh_error_only() -> None:
    with session_gone():
        zenoh.Config().insert_json5("no/such/key", "1")


def test_the_transport_maps_what_zenoh_refuses() -> None:
    with pytest.raises(ConfigError, match=r"^zenoh config transport/link/tx/lease = 'x': "):
        make_config(options={"transport/link/tx/lease": "x"})
    config = make_config(mode="client", connect=["tcp/127.0.0.1:1"], connect_retry=False)
    with pytest.raises(TransportError, match=r"^opening the Zenoh session failed: "):
        ZenohTransport.open(config, run="t", agent=0, neighbours=[1], n=1)


class _Entity:
    def __init__(self, fails: bool) -> None:
        self.fails, self.undeclared = fails, False

    def undeclare(self) -> None:
        if self.fails:
            zenoh.Config().insert_json5("no/such/key", "1")  # a real ZError
        self.undeclared = True


def test_undeclare_goes_on_past_an_entity_that_fails() -> None:
    first, second = _Entity(fails=True), _Entity(fails=False)
    undeclare(first, None, second)
    assert second.undeclared and not first.undeclared
