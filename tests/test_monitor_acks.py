"""The monitor's receipts (:class:`~dat_runtime.runtime.monitor_wire.Acks`): what goes out, to
whom, and that it is on disk first."""

from __future__ import annotations

import numpy as np

from dat_runtime.runtime.monitor_wire import Acks
from dat_runtime.transport import codec, keys


class _Session:
    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes, **_: object) -> None:
        self.puts.append((key, payload))


class _Journal:
    def __init__(self, session: _Session) -> None:
        self.session, self.synced_before = session, []

    def sync(self) -> None:
        self.synced_before.append(len(self.session.puts))


class _Assembler:
    class params:
        n_agents, stages = 4, 10

    def __init__(self) -> None:
        self.begin, self.end = np.array([0, 5, 0, 0]), np.array([10, 20, 0, 3])

    def held(self) -> tuple[np.ndarray, np.ndarray]:
        return self.begin.copy(), self.end.copy()


def test_receipts_are_the_codecs_acks_sent_when_they_change_after_a_sync() -> None:
    session, asm = _Session(), _Assembler()
    journal = _Journal(session)
    acks = Acks(session, journal, asm, "r", codec.run_id("r"))

    def sent() -> dict[int, bytes]:
        out = {keys.agent_of(k, "r"): p for k, p in session.puts}
        session.puts.clear()
        return out

    acks.send(0.5)
    expected = {
        i: codec.encode(codec.Kind.ACK, codec.run_id("r"), i, int(h), 10, [float(b)])
        for i, (b, h) in enumerate(zip(asm.begin, asm.end, strict=True))
        if h > 0
    }
    assert sent() == expected  # agent 2 holds nothing: no receipt
    assert journal.synced_before == [0]  # the journal was synced before the first put
    for i, payload in expected.items():
        msg = codec.decode(
            payload, kind=codec.Kind.ACK, run=codec.run_id("r"), sender=i, step=0, window=2**40
        )
        assert (msg.step, msg.values[0]) == (asm.end[i], asm.begin[i])
    acks.send(0.6)  # within ACK_EVERY_S: nothing
    asm.end[3] = 9
    acks.send(0.8)  # only what changed
    assert list(sent()) == [3]
    acks.send(1.0)  # unchanged: nothing
    assert sent() == {}
    acks.send(1.7)  # every second, every agent holding steps
    assert sorted(sent()) == [0, 1, 3]
