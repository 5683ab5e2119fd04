"""Wire codec and key layout: round trips, and every malformed payload rejected with CodecError."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dat_runtime.errors import CodecError, ConfigError
from dat_runtime.transport import codec, keys
from dat_runtime.transport.codec import Kind

RUN = codec.run_id("paper")
HDR = struct.Struct("<4sBBHIIQQII")


def _pred(step: int = 7, agent: int = 2, values=(1.0, -2.5, 3.25)) -> bytes:
    return codec.encode_prediction(RUN, agent, step, np.asarray(values))


def _decode(payload: bytes, **kw):
    args = {"run": RUN, "sender": 2, "step": 7, "window": 3, "n": 3} | kw
    return codec.decode_prediction(payload, **args)


def _patch(payload: bytes, **fields) -> bytes:
    names = ("magic", "version", "kind", "flags", "agent", "n", "run", "step", "count", "reserved")
    head = dict(zip(names, HDR.unpack_from(payload), strict=True)) | fields
    return HDR.pack(*(head[k] for k in names)) + payload[HDR.size :]


# -- round trips ---------------------------------------------------------------------------------


def test_header_layout_matches_the_documented_offsets() -> None:
    payload = _pred()
    assert codec.HEADER_SIZE == 40 and len(payload) == 40 + 3 * 8
    assert payload[:4] == b"DATR" and payload[4] == 1 and payload[5] == Kind.PREDICTION
    assert int.from_bytes(payload[8:12], "little") == 2
    assert int.from_bytes(payload[12:16], "little") == 3
    assert int.from_bytes(payload[16:24], "little") == RUN
    assert int.from_bytes(payload[24:32], "little") == 7
    assert int.from_bytes(payload[32:36], "little") == 3
    assert np.frombuffer(payload, "<f8", offset=40).tolist() == [1.0, -2.5, 3.25]


def test_run_id_is_blake2b_of_the_name() -> None:
    import hashlib

    digest = hashlib.blake2b(b"paper", digest_size=8).digest()
    assert codec.run_id("paper") == int.from_bytes(digest, "little")
    assert codec.run_id("paper") != codec.run_id("paper2")


@settings(max_examples=200, deadline=None)
@given(
    values=st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=64),
    agent=st.integers(0, 2**32 - 1),
    step=st.integers(0, 2**64 - 1),
)
def test_prediction_round_trip(values: list[float], agent: int, step: int) -> None:
    payload = codec.encode_prediction(RUN, agent, step, np.array(values))
    msg = codec.decode_prediction(
        payload, run=RUN, sender=agent, step=step, window=0, n=len(values)
    )
    assert msg.kind == Kind.PREDICTION and msg.agent == agent and msg.step == step
    assert msg.n == len(values) and msg.run_id == RUN
    assert msg.values.tobytes() == np.array(values, dtype="<f8").tobytes()  # bit-exact, -0.0 too
    assert not msg.values.flags.writeable


def test_telemetry_and_measurement_round_trip() -> None:
    tel = codec.encode(Kind.TELEMETRY, RUN, 1, 5, 10, np.array([1.0, np.nan, 2.0]))
    msg = codec.decode(tel, kind=Kind.TELEMETRY, run=RUN, sender=1, step=5, window=0)
    assert msg.n == 10 and np.isnan(msg.values[1]) and msg.values.shape == (3,)
    meas = codec.encode(Kind.MEASUREMENT, RUN, 1, 5, 0, [0.5])
    assert codec.decode(
        meas, kind=Kind.MEASUREMENT, run=RUN, sender=1, step=5, window=0
    ).values.tolist() == [0.5]


def test_bytearray_and_memoryview_inputs_give_read_only_values() -> None:
    for buf in (bytearray(_pred()), memoryview(bytearray(_pred()))):
        msg = _decode(buf)
        assert msg.values.tolist() == [1.0, -2.5, 3.25] and not msg.values.flags.writeable


# -- rejection -----------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_garbage_is_rejected(garbage: bytes) -> None:
    with pytest.raises(CodecError):
        _decode(garbage)


# One header field of a valid prediction (run RUN, agent 2, step 7, n = 3; decoded with window 3)
# set to a wrong value: the strategy of wrong values, and the check that must refuse it.
_WRONG_FIELD = {
    "magic": (st.binary(min_size=4, max_size=4).filter(lambda b: b != b"DATR"), "^bad magic"),
    "version": (st.integers(0, 255).filter(lambda v: v != 1), "^unsupported format version"),
    "kind": (st.integers(0, 255).filter(lambda k: k != Kind.PREDICTION), "^message kind"),
    "flags": (st.integers(1, 255), "^reserved fields not zero"),
    "reserved": (st.integers(1, 2**32 - 1), "^reserved fields not zero"),
    "count": (st.integers(0, 2**32 - 1).filter(lambda c: c != 3), "header announces"),
    "run": (st.integers(0, 2**64 - 1).filter(lambda r: r != RUN), "^run id"),
    "agent": (st.integers(0, 2**32 - 1).filter(lambda a: a != 2), "^sender id"),
    "n": (st.integers(0, 2**32 - 1).filter(lambda n: n != 3), r"stages, expected 3$"),
    "step": (
        st.one_of(st.integers(0, 3), st.integers(11, 2**64 - 1)),
        r"outside the window \[4, 10\]$",
    ),
}


@settings(max_examples=300, deadline=None)
@given(field=st.sampled_from(sorted(_WRONG_FIELD)), data=st.data())
def test_a_wrong_header_field_is_refused_by_its_own_check(field: str, data) -> None:
    wrong, check = _WRONG_FIELD[field]
    value = data.draw(wrong, label=field)
    with pytest.raises(CodecError, match=check):
        _decode(_patch(_pred(), **{field: value}))


def _one(payload: bytes, sender: int, step: int, window: int):
    try:
        return _decode(payload, sender=sender, step=step, window=window)
    except CodecError:
        return None


# a batch: valid predictions, each wrong header field, non-finite values, other lengths
_BATCH_ITEM = st.one_of(
    st.builds(
        lambda agent, step, values: _pred(step, agent, values),
        st.integers(0, 4),
        st.integers(0, 12),
        st.lists(st.floats(-1e300, 1e300), min_size=3, max_size=3),
    ),
    st.sampled_from(sorted(_WRONG_FIELD)).flatmap(
        lambda f: _WRONG_FIELD[f][0].map(lambda v, f=f: _patch(_pred(), **{f: v}))
    ),
    st.builds(
        lambda at, bad: _pred(values=[bad if i == at else 1.0 for i in range(3)]),
        st.integers(0, 2),
        st.sampled_from([np.nan, np.inf, -np.inf]),
    ),
    st.binary(max_size=120),
    st.builds(lambda cut: _pred()[:cut], st.integers(0, 63)),
)


@settings(max_examples=300, deadline=None)
@given(
    batch=st.lists(st.tuples(_BATCH_ITEM, st.integers(0, 4)), max_size=12),
    step=st.integers(0, 2**64 - 1) | st.integers(0, 12),
    window=st.sampled_from([0, 3, 2**62, 2**64]),
)
def test_a_batch_decode_takes_exactly_what_decoding_each_payload_takes(batch, step, window) -> None:
    """decode_predictions (one numpy pass) against decode_prediction of each payload alone."""
    payloads, senders = [p for p, _ in batch], [j for _, j in batch]
    ok, steps, values = codec.decode_predictions(
        payloads, senders, run=RUN, step=step, window=window, n=3
    )
    assert len(ok) == len(steps) == len(values) == len(batch)
    for r, (payload, sender) in enumerate(batch):
        alone = _one(payload, sender, step, window)
        assert ok[r] == (alone is not None), (payload, sender)
        if alone is not None:
            assert steps[r] == alone.step
            assert values[r].tobytes() == alone.values.tobytes()
    assert not values.flags.writeable


@settings(max_examples=100, deadline=None)
@given(
    at=st.integers(0, 2),
    bad=st.sampled_from([np.nan, np.inf, -np.inf]),
    values=st.lists(st.floats(-1e300, 1e300), min_size=3, max_size=3),
)
def test_a_non_finite_value_anywhere_is_refused(at: int, bad: float, values: list[float]) -> None:
    values[at] = bad
    with pytest.raises(CodecError, match=r"^non-finite value"):
        _decode(_pred(values=values))


@settings(max_examples=100, deadline=None)
@given(size=st.integers(0, 200).filter(lambda k: k != 64))
def test_a_payload_of_another_size_is_refused(size: int) -> None:
    """Cut short or padded (with valid bytes): below 40 bytes the header check, else the count."""
    payload = (_pred() + _pred())[:size]
    check = "shorter than the 40-byte header" if size < 40 else "header announces 3 values"
    with pytest.raises(CodecError, match=check):
        _decode(payload)


@pytest.mark.parametrize("cut", [0, 1, 39, 40, 47, 63])
def test_truncated_payload_is_rejected(cut: int) -> None:
    with pytest.raises(CodecError):
        _decode(_pred()[:cut])


@pytest.mark.parametrize("extra", [b"\0", b"\0" * 8, b"x" * 1000])
def test_oversized_payload_is_rejected(extra: bytes) -> None:
    with pytest.raises(CodecError, match="announces"):
        _decode(_pred() + extra)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_prediction_is_rejected(bad: float) -> None:
    with pytest.raises(CodecError, match="non-finite"):
        _decode(_pred(values=(1.0, bad, 3.0)))


def test_infinite_telemetry_is_rejected() -> None:
    tel = codec.encode(Kind.TELEMETRY, RUN, 1, 5, 1, [np.inf])
    with pytest.raises(CodecError, match="infinite"):
        codec.decode(tel, kind=Kind.TELEMETRY, run=RUN, sender=1, step=5, window=0)


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"magic": b"DATX"}, "magic"),
        ({"version": 2}, "version"),
        ({"version": 0}, "version"),
        ({"kind": Kind.TELEMETRY}, "kind"),
        ({"kind": 9}, "kind"),
        ({"flags": 1}, "reserved"),
        ({"reserved": 7}, "reserved"),
        ({"run": RUN ^ 1}, "run id"),
        ({"agent": 3}, "sender id"),
        ({"n": 4}, "n = 4"),
        ({"count": 2}, "announces"),
    ],
)
def test_bad_header_fields_are_rejected(fields: dict, match: str) -> None:
    with pytest.raises(CodecError, match=match):
        _decode(_patch(_pred(), **fields))


def test_prediction_count_must_equal_n() -> None:
    payload = _patch(codec.encode_prediction(RUN, 2, 7, np.zeros(4)), n=3)
    with pytest.raises(CodecError, match="4 values for n = 3"):
        _decode(payload)


def test_measurement_must_carry_one_value() -> None:
    meas = codec.encode(Kind.MEASUREMENT, RUN, 1, 5, 0, [0.5, 0.25])
    with pytest.raises(CodecError, match="measurement"):
        codec.decode(meas, kind=Kind.MEASUREMENT, run=RUN, sender=1, step=5, window=0)


@pytest.mark.parametrize(
    ("step", "ok"), [(3, False), (4, True), (7, True), (10, True), (11, False)]
)
def test_step_window(step: int, ok: bool) -> None:
    payload = _pred(step=step)
    if ok:
        assert _decode(payload, step=7, window=3).step == step
    else:
        with pytest.raises(CodecError, match="window"):
            _decode(payload, step=7, window=3)


def test_step_window_near_zero_and_at_u64_max() -> None:
    assert _decode(_pred(step=0), step=1, window=3).step == 0
    top = 2**64 - 1
    assert _decode(_pred(step=top), step=top, window=3).step == top


def test_encode_refuses_fields_out_of_range() -> None:
    with pytest.raises(CodecError):
        codec.encode_prediction(RUN, -1, 0, np.zeros(2))
    with pytest.raises(CodecError):
        codec.encode_prediction(RUN, 0, 2**64, np.zeros(2))
    with pytest.raises(CodecError):
        codec.encode_prediction(RUN, 0, 0, np.zeros((2, 2)))
    with pytest.raises(CodecError):
        codec.encode(7, RUN, 0, 0, 1, [1.0])  # type: ignore[arg-type]


# -- keys ----------------------------------------------------------------------------------------


def test_key_layout_and_parsing() -> None:
    assert keys.predicted("r1", 3) == "dat/r1/agent/3/predicted"
    assert keys.telemetry("r1", 3) == "dat/r1/agent/3/telemetry"
    assert keys.measurement("r1", 3) == "dat/r1/agent/3/measurement"
    assert keys.alive("r1", 3) == "dat/r1/alive/3"
    assert keys.all_telemetry("r1") == "dat/r1/agent/*/telemetry"
    assert keys.all_alive("r1") == "dat/r1/alive/*"
    for build in (keys.predicted, keys.telemetry, keys.measurement, keys.alive):
        assert keys.agent_of(build("r1", 4_000_000_000), "r1") == 4_000_000_000


@pytest.mark.parametrize("run", ["", "a*b", "a$b", "a/b", "a#b", "a?b", "a b", "a\tb", "x\x00"])
def test_bad_run_names_are_refused(run: str) -> None:
    with pytest.raises(ConfigError):
        keys.predicted(run, 0)


@pytest.mark.parametrize(
    "key",
    [
        "dat/r1/agent/x/predicted",
        "dat/r1/agent/01/predicted",
        "dat/r1/agent/-1/predicted",
        "dat/r1/agent/4294967296/predicted",
        "dat/r1/agent/1/other",
        "dat/r1/alive",
        "dat/r2/agent/1/predicted",
        "zzz/r1/agent/1/predicted",
    ],
)
def test_foreign_keys_are_rejected(key: str) -> None:
    with pytest.raises(CodecError):
        keys.agent_of(key, "r1")


def test_agent_ids_must_fit_u32() -> None:
    with pytest.raises(ConfigError):
        keys.predicted("r1", 2**32)
    with pytest.raises(ConfigError):
        keys.alive("r1", -1)
