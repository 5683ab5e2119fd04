"""Deterministic in-process transport: N agents in one process share a hub, in lockstep.

Every publication goes through the wire codec (encode, then validated decode on collect), so the
in-process run sees exactly what a Zenoh run would see, minus the network.  ``collect(m)`` returns
the neighbours' step-m publications.  A neighbour that has closed its transport is gone: its entry
is ``None`` and counted as ``lost``.  A live neighbour that has not published step m is a lockstep
violation (in a single thread nothing could ever publish it): after ``timeout`` seconds (0 by
default; set it when agents run in threads) ``collect`` raises TransportError.

Typical single-threaded use::

    hub = InProcessHub({0: [1], 1: [0, 2], 2: [1]})
    ts = [hub.transport(i) for i in range(3)]
    for m in range(steps):
        for i, t in enumerate(ts):
            t.publish(m, x_hat[i])
        inboxes = [t.collect(m) for t in ts]
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Mapping

import numpy as np
from numpy.typing import NDArray

from dat_runtime.errors import CodecError, ConfigError, TransportError
from dat_runtime.transport import codec, keys
from dat_runtime.transport.base import Inbox, LinkCounters

__all__ = ["InProcessHub", "InProcessTransport"]


class InProcessHub:
    """Shared state of one in-process run: the graph, the posted payloads, the telemetry sink."""

    def __init__(
        self,
        neighbours: Mapping[int, Iterable[int]],
        *,
        run: str = "inprocess",
        n: int | None = None,
        window: int = 1024,
        timeout: float = 0.0,
        telemetry_sink: Callable[[codec.Message], None] | None = None,
    ) -> None:
        self.run = keys.validate_run(run)
        self.run_id = codec.run_id(run)
        self.n = n
        self.window = window
        self.timeout = timeout
        self.telemetry_sink = telemetry_sink
        self._graph: dict[int, tuple[int, ...]] = {}
        for i, nbrs in neighbours.items():
            nb = tuple(sorted(set(nbrs)))
            if i in nb:
                raise ConfigError(f"agent {i} lists itself as a neighbour")
            self._graph[i] = nb
        for i, nb in self._graph.items():
            missing = [j for j in nb if j not in self._graph]
            if missing:
                raise ConfigError(f"agent {i} has unknown neighbours {missing}")
        self._cond = threading.Condition()
        self._posts: dict[int, dict[int, bytes]] = {i: {} for i in self._graph}
        self._closed: set[int] = set()
        self._open: set[int] = set()
        self._last_collected: dict[tuple[int, int], int] = {}  # (receiver, sender) -> step

    @property
    def agents(self) -> tuple[int, ...]:
        """All agent ids of the hub, sorted."""
        return tuple(sorted(self._graph))

    def neighbours_of(self, agent: int) -> tuple[int, ...]:
        """Neighbour ids of ``agent``, sorted."""
        return self._graph[agent]

    def transport(self, agent: int) -> InProcessTransport:
        """The transport of ``agent`` (one per agent)."""
        if agent not in self._graph:
            raise ConfigError(f"agent {agent} is not in the hub's graph")
        with self._cond:
            if agent in self._open or agent in self._closed:
                raise TransportError(f"agent {agent} already has a transport")
            self._open.add(agent)
        return InProcessTransport(self, agent)

    # -- used by InProcessTransport -------------------------------------------------------------

    def _post(self, sender: int, step: int, payload: bytes) -> None:
        with self._cond:
            if sender in self._closed:
                raise TransportError(f"agent {sender} publishes after close()")
            self._posts[sender][step] = payload
            self._cond.notify_all()

    def _take(self, receiver: int, sender: int, step: int) -> bytes | None:
        """Payload of ``sender`` for ``step``, or None if the sender is gone."""
        with self._cond:
            end = time.monotonic() + self.timeout
            while step not in self._posts[sender]:
                if sender in self._closed:
                    return None
                left = end - time.monotonic()
                if left <= 0:
                    raise TransportError(
                        f"lockstep violation: agent {receiver} collects step {step} but live "
                        f"neighbour {sender} has not published it"
                    )
                self._cond.wait(left)
            payload = self._posts[sender][step]
            self._last_collected[(receiver, sender)] = step
            self._prune(sender)
            return payload

    def _prune(self, sender: int) -> None:
        # drop what every live receiver of ``sender`` has already collected
        receivers = [i for i, nb in self._graph.items() if sender in nb and i not in self._closed]
        done = min((self._last_collected.get((i, sender), -1) for i in receivers), default=None)
        posts = self._posts[sender]
        if done is None:
            posts.clear()
            return
        for s in [s for s in posts if s < done]:
            del posts[s]

    def _close(self, agent: int) -> None:
        with self._cond:
            self._closed.add(agent)
            self._open.discard(agent)
            for j in self._graph[agent]:
                self._prune(j)
            self._cond.notify_all()


class InProcessTransport:
    """One agent's end of an :class:`InProcessHub` (implements the Transport protocol)."""

    def __init__(self, hub: InProcessHub, agent: int) -> None:
        self._hub = hub
        self._agent = agent
        self._neighbours = hub.neighbours_of(agent)
        self._counters = {j: LinkCounters() for j in self._neighbours}
        self._closed = False

    @property
    def agent(self) -> int:
        """This agent's id."""
        return self._agent

    @property
    def neighbours(self) -> tuple[int, ...]:
        """Neighbour ids, sorted."""
        return self._neighbours

    def publish(self, step: int, predicted: NDArray[np.float64]) -> None:
        """Post the step-``step`` prediction (encoded as on the wire)."""
        if self._closed:
            raise TransportError("publish on a closed transport")
        payload = codec.encode_prediction(self._hub.run_id, self._agent, step, predicted)
        self._hub._post(self._agent, step, payload)

    def collect(self, step: int, deadline: float | None = None) -> Inbox:
        """Neighbours' step-``step`` predictions; ``deadline`` is ignored (always lockstep)."""
        if self._closed:
            raise TransportError("collect on a closed transport")
        hub = self._hub
        inbox: Inbox = {}
        for j in self._neighbours:
            payload = hub._take(self._agent, j, step)
            c = self._counters[j]
            if payload is None:
                c.lost += 1
                inbox[j] = None
                continue
            try:
                msg = codec.decode(
                    payload,
                    kind=codec.Kind.PREDICTION,
                    run=hub.run_id,
                    sender=j,
                    step=step,
                    window=0,
                    n=hub.n,
                )
            except CodecError:
                c.invalid += 1
                inbox[j] = None
                continue
            c.received += 1
            inbox[j] = msg.values
        return inbox

    def publish_telemetry(self, step: int, values: NDArray[np.float64]) -> None:
        """Hand a telemetry vector to the hub's sink, through the codec."""
        sink = self._hub.telemetry_sink
        if sink is None:
            return
        n = self._hub.n if self._hub.n is not None else 0
        payload = codec.encode(codec.Kind.TELEMETRY, self._hub.run_id, self._agent, step, n, values)
        sink(
            codec.decode(
                payload,
                kind=codec.Kind.TELEMETRY,
                run=self._hub.run_id,
                sender=self._agent,
                step=step,
                window=0,
            )
        )

    def counters(self) -> dict[int, LinkCounters]:
        """A snapshot of the per-neighbour counters."""
        return {j: c.copy() for j, c in self._counters.items()}

    def counters_view(self) -> Mapping[int, LinkCounters]:
        """The per-neighbour counters themselves (:meth:`Transport.counters_view`)."""
        return self._counters

    def close(self) -> None:
        """Leave the hub: neighbours see this agent as gone from now on."""
        if not self._closed:
            self._closed = True
            self._hub._close(self._agent)

    def __enter__(self) -> InProcessTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
