"""Zenoh transport: one agent's publisher, neighbour subscribers and liveliness (DESIGN §4).

Per agent i, on the keys of :mod:`dat_runtime.transport.keys`:

- FIFO-channel subscribers on each neighbour's ``predicted`` key, declared first;
- a FIFO-channel liveliness subscriber on ``dat/<run>/alive/*`` (with history);
- optionally (``measurements=True``) a FIFO-channel subscriber on its own ``measurement`` key,
  drained by :meth:`ZenohTransport.drain_measurements`;
- publishers on its own ``predicted`` and ``telemetry`` keys with ``CongestionControl.BLOCK``
  (the default, DROP, silently loses messages under load; here loss may only come from the shim);
  the telemetry publisher is a zenoh-ext *advanced* publisher that keeps the last
  ``telemetry_cache`` batches, sequence-numbers them (with a periodic heartbeat) and announces
  itself, so a monitor that was down (crashed, restarting) recovers what it missed from the cache;
- a ring-channel subscriber on its own ``ack`` key: the monitor's receipt of its telemetry
  (:meth:`ZenohTransport.wait_acknowledged`);
- its liveliness token ``dat/<run>/alive/<i>``, declared **last**, so a neighbour that sees the
  token knows i's subscribers exist.

``wait_ready(timeout)`` is the start barrier: every neighbour's token is seen and the prediction
publisher has matching subscribers (a put right after a remote subscriber appears can be lost).
``wait_telemetry_ready(timeout)`` waits for the monitor's liveliness token, declared after its
telemetry subscriber (early telemetry would be recovered from the cache anyway).

``collect(m)`` (lockstep) drains the subscribers and waits, polling with a short back-off, until
every live neighbour's step-m message is in.  A neighbour whose token disappears (process exit,
SIGKILL: ~ms; a hung process: after the session lease) or that stays silent for ``timeout``
seconds is given up on for this step and counted as ``lost``.  After a token disappears its
sender is still waited for during ``gone_grace`` seconds (once per disappearance): the token's
removal can overtake the last messages the neighbour sent before closing (seen in about 1 of 30
clean shutdowns here).  Messages for later steps are kept
for their step; messages for closed steps are counted as ``late``; payloads that fail validation
(including a step more than ``window`` away) as ``invalid``.  ``collect(m, deadline=t)``
(realtime) waits at most until ``time.monotonic() >= t``; whatever is missing then is lost.

Back-pressure: samples wait in bounded FIFO channels (``capacity`` per neighbour) until the next
``collect`` drains them, and publishers BLOCK.  A transport left open without collecting will,
after ``capacity`` steps plus what the socket buffers hold, stall its neighbours' publishers
(checked: with capacity 4 and 800-byte payloads the sender blocked after ~4800 puts); close it
when the agent stops.

Processes: never ``fork`` after ``import zenoh`` (a forked child hangs in ``zenoh.open``); start
agents with :mod:`subprocess` or the ``spawn`` start method.  Always ``close()`` (or use ``with``).

Peer mode needs a direct link between neighbours: peers do not forward for each other.  Zenoh's
gossip (on by default) makes those links by itself once every peer knows one common peer
(checked: 0 ← 1 ← 2 connected in a chain, 0 and 2 exchange; with gossip off they never see each
other).  Otherwise give each agent a ``listen`` endpoint and let it ``connect`` to its
neighbours', or connect every agent to a router (a Python session in router mode works).
"""

from __future__ import annotations

import json
import math
import socket
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import zenoh
import zenoh.ext
from numpy.typing import NDArray

from dat_runtime.errors import CodecError, ConfigError, TransportError
from dat_runtime.transport import codec, keys
from dat_runtime.transport.base import Inbox, LinkCounters

__all__ = [
    "Mode",
    "make_config",
    "loopback",
    "free_tcp_ports",
    "ZenohTransport",
]

Mode = Literal["peer", "client", "router"]


def loopback(port: int) -> str:
    """The loopback TCP endpoint ``tcp/127.0.0.1:<port>``."""
    return f"tcp/127.0.0.1:{int(port)}"


def free_tcp_ports(count: int) -> list[int]:
    """``count`` distinct TCP ports on 127.0.0.1 that were free a moment ago (tests, benches)."""
    socks: list[socket.socket] = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as e:
        raise ConfigError(f"zenoh config {key} = {value!r}: {e}") from None


def make_config(
    *,
    mode: Mode | None = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    multicast_scouting: bool | None = None,
    connect_retry: bool | None = None,
    connect_timeout_ms: int = 10_000,
    retry_period_ms: tuple[int, int] = (100, 1_000),
    lease_ms: int | None = None,
    options: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Build a ``zenoh.Config`` from typed arguments.

    - ``config_file``: start from this JSON5 file instead of the defaults; the other arguments
      are applied on top of it (``listen`` / ``connect`` only when non-empty, ``mode`` only when
      not None: None keeps the file's mode, or Zenoh's default, peer).
    - ``multicast_scouting``: None turns it off without a config file (one host, no multicast;
      peers are given endpoints) and keeps the file's setting with one.
    - ``connect_retry``: keep trying the ``connect`` endpoints for ``connect_timeout_ms`` (−1:
      forever) with back-off ``retry_period_ms = (initial, max)``.  Default: on for clients
      (a client started before its router would otherwise exit at once), off otherwise.
    - ``lease_ms``: session lease; a hung peer's liveliness token disappears after it (10 s
      default in Zenoh; 1 s makes a stuck neighbour count as gone quickly).
    - ``options``: any further ``{"path/in/config": value}`` pairs (values as Python objects).

    Raises ConfigError for invalid values (Zenoh rejects unknown keys).
    """
    if mode not in ("peer", "client", "router", None):
        raise ConfigError(f"zenoh mode must be peer, client or router, got {mode!r}")
    if config_file is not None:
        try:
            config = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as e:
            raise ConfigError(f"zenoh config file {config_file}: {e}") from None
    else:
        config = zenoh.Config()
    if mode is None:
        mode = json.loads(config.get_json("mode")) or "peer"  # null: the file does not say
    _insert(config, "mode", mode)
    if multicast_scouting is None and config_file is None:
        multicast_scouting = False
    if multicast_scouting is not None:
        _insert(config, "scouting/multicast/enabled", bool(multicast_scouting))
    if listen:
        _insert(config, "listen/endpoints", list(listen))
    if connect:
        _insert(config, "connect/endpoints", list(connect))
    if connect_retry is None:
        connect_retry = mode == "client"
    if connect_retry:
        init, top = retry_period_ms
        _insert(config, "connect/timeout_ms", int(connect_timeout_ms))
        _insert(config, "connect/exit_on_failure", False)
        _insert(
            config,
            "connect/retry",
            {"period_init_ms": int(init), "period_max_ms": int(top), "period_increase_factor": 2},
        )
    if lease_ms is not None:
        if lease_ms <= 0:
            raise ConfigError(f"lease_ms must be positive, got {lease_ms}")
        _insert(config, "transport/link/tx/lease", int(lease_ms))
    for key, value in (options or {}).items():
        _insert(config, key, value)
    return config


class ZenohTransport:
    """One agent's Transport over a Zenoh session (see the module docstring)."""

    def __init__(
        self,
        session: zenoh.Session,
        *,
        run: str,
        agent: int,
        neighbours: Iterable[int],
        n: int,
        timeout: float = 5.0,
        window: int = 1024,
        capacity: int = 1024,
        poll: tuple[float, float] = (1e-5, 5e-4),
        gone_grace: float = 0.1,
        measurements: bool = False,
        own_session: bool = False,
        telemetry_cache: int = 1024,
        heartbeat_s: float = 0.5,
    ) -> None:
        keys.validate_run(run)
        nb = tuple(sorted(set(neighbours)))
        if agent in nb:
            raise ConfigError(f"agent {agent} lists itself as a neighbour")
        if n < 1:
            raise ConfigError(f"n must be >= 1, got {n}")
        if timeout <= 0 or window < 1 or capacity < 1 or telemetry_cache < 1:
            raise ConfigError("timeout must be > 0, window, capacity and telemetry_cache >= 1")
        self._session = session
        self._own_session = own_session
        self._run = run
        self._run_id = codec.run_id(run)
        self._agent = agent
        self._neighbours = nb
        self._n = n
        self.timeout = float(timeout)
        self._window = window
        self._poll = poll
        self._counters = {j: LinkCounters() for j in nb}
        self._pending: dict[int, dict[int, NDArray[np.float64]]] = {j: {} for j in nb}
        self._alive: set[int] = set()
        self._gone_since: dict[int, float] = {}  # neighbour -> when its token disappeared
        self._grace = float(gone_grace)
        self._step = 0  # the step messages are validated against while draining
        self._closed = False
        self._meas_sub: Any = None
        self.measurement_invalid = 0  # measurement payloads that failed validation
        self._acked = 0  # steps the monitor said it holds
        fifo = zenoh.handlers.FifoChannel
        block = zenoh.CongestionControl.BLOCK
        try:
            self._subs = {
                j: session.declare_subscriber(keys.predicted(run, j), fifo(capacity)) for j in nb
            }
            if measurements:
                self._meas_sub = session.declare_subscriber(
                    keys.measurement(run, agent), fifo(capacity)
                )
            self._live_sub = session.liveliness().declare_subscriber(
                keys.all_alive(run), fifo(capacity), history=True
            )
            self._pub = session.declare_publisher(
                keys.predicted(run, agent), congestion_control=block
            )
            # a ring, not a FIFO: the agent reads acks only at the end, and a full FIFO would
            # block the session's receiving thread; the newest ack says all
            self._ack_sub = session.declare_subscriber(
                keys.ack(run, agent), zenoh.handlers.RingChannel(4)
            )
            self._tel_pub = zenoh.ext.declare_advanced_publisher(
                session,
                keys.telemetry(run, agent),
                congestion_control=block,
                cache=zenoh.ext.CacheConfig(
                    max_samples=telemetry_cache,
                    # a reply dropped under load would be a hole in a restarted monitor's trace
                    replies_config=zenoh.ext.RepliesConfig(congestion_control=block),
                ),
                # periodic, not sporadic: after the agent's last batch it still tells a monitor
                # that came back how far it got, so a missing tail is asked for
                sample_miss_detection=zenoh.ext.MissDetectionConfig(
                    heartbeat=heartbeat_s, sporadic_heartbeat=None
                ),
                publisher_detection=True,
            )
            self._token = session.liveliness().declare_token(keys.alive(run, agent))
        except zenoh.ZError as e:
            self.close()
            raise TransportError(f"agent {agent}: declaring Zenoh entities failed: {e}") from None

    @classmethod
    def open(cls, config: zenoh.Config, **kwargs: Any) -> ZenohTransport:
        """Open a session from ``config`` and build a transport owning it (closed by ``close``).

        Keyword arguments are those of the constructor (``run``, ``agent``, ``neighbours``,
        ``n``, ...).
        """
        try:
            session = zenoh.open(config)
        except zenoh.ZError as e:
            raise TransportError(f"opening the Zenoh session failed: {e}") from None
        try:
            return cls(session, own_session=True, **kwargs)
        except BaseException:
            session.close()
            raise

    # -- properties ------------------------------------------------------------------------------

    @property
    def agent(self) -> int:
        """This agent's id."""
        return self._agent

    @property
    def neighbours(self) -> tuple[int, ...]:
        """Neighbour ids, sorted."""
        return self._neighbours

    @property
    def n(self) -> int:
        """Number of stages."""
        return self._n

    @property
    def run(self) -> str:
        """The run name."""
        return self._run

    @property
    def run_id(self) -> int:
        """The run id carried in every header."""
        return self._run_id

    @property
    def session(self) -> zenoh.Session:
        """The underlying session."""
        return self._session

    def alive(self) -> frozenset[int]:
        """Neighbours whose liveliness token is currently seen."""
        self._poll_liveliness()
        return frozenset(self._alive)

    # -- start barrier ---------------------------------------------------------------------------

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Block until every neighbour is alive and the publisher has matching subscribers.

        Raises TransportError on timeout, naming the missing neighbours.
        """
        end = time.monotonic() + timeout
        while True:
            self._poll_liveliness()
            missing = [j for j in self._neighbours if j not in self._alive]
            matching = not self._neighbours or self._pub.matching_status.matching
            if not missing and matching:
                return
            if time.monotonic() >= end:
                raise TransportError(
                    f"agent {self._agent}: not ready after {timeout} s (neighbours not seen: "
                    f"{missing}, publisher matching: {matching})"
                )
            time.sleep(0.002)

    def wait_telemetry_ready(self, timeout: float = 10.0) -> None:
        """Block until the monitor's liveliness token is seen (it is declared after the
        monitor's telemetry subscriber).

        Raises TransportError on timeout.
        """
        end = time.monotonic() + timeout
        key = keys.monitor_alive(self._run)
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise TransportError(
                    f"agent {self._agent}: no telemetry subscriber (monitor) after {timeout} s"
                )
            replies = self._session.liveliness().get(key, timeout=min(left, 1.0))
            if any(reply.ok is not None for reply in replies):
                return
            time.sleep(0.01)

    def acknowledged(self) -> int:
        """How many of this agent's steps the monitor last said it holds (from step 0 on)."""
        while (sample := self._ack_sub.try_recv()) is not None:
            try:
                msg = codec.decode(
                    sample.payload.to_bytes(),
                    kind=codec.Kind.ACK,
                    run=self._run_id,
                    sender=self._agent,
                    step=2**63,
                    window=2**63,
                    n=self._n,
                )
            except CodecError:
                continue
            self._acked = max(self._acked, msg.step)
        return self._acked

    def wait_acknowledged(self, steps: int, timeout: float) -> int:
        """Wait until the monitor holds ``steps`` steps of this agent, at most ``timeout`` s;
        returns how many it holds (the agent's telemetry cache serves a restarted monitor
        meanwhile)."""
        end = time.monotonic() + timeout
        while self.acknowledged() < steps and time.monotonic() < end:
            time.sleep(0.01)
        return self._acked

    # -- per step --------------------------------------------------------------------------------

    def publish(self, step: int, predicted: NDArray[np.float64]) -> None:
        """Publish x̂_i(m+τ|m), shape (n,), for step ``step``."""
        if np.shape(predicted) != (self._n,):
            shape = np.shape(predicted)
            raise TransportError(f"prediction of shape {shape}, expected ({self._n},)")
        self._pub.put(codec.encode_prediction(self._run_id, self._agent, step, predicted))

    def publish_telemetry(self, step: int, values: NDArray[np.float64]) -> None:
        """Publish a telemetry vector (any length) for the monitor."""
        self._tel_pub.put(
            codec.encode(codec.Kind.TELEMETRY, self._run_id, self._agent, step, self._n, values)
        )

    def collect(self, step: int, deadline: float | None = None) -> Inbox:
        """Neighbours' step-``step`` predictions (lockstep, or realtime with a deadline)."""
        if self._closed:
            raise TransportError("collect on a closed transport")
        self._step = step
        end = time.monotonic() + self.timeout if deadline is None else deadline
        first, top = self._poll
        pause = 0.0
        waiting = self._neighbours
        while True:
            # liveliness first, then the queues: a message sent just before its sender's exit
            # is still taken
            self._poll_liveliness()
            now = time.monotonic()
            waiting = [j for j in waiting if not self._drain(j) and self._expected(j, now)]
            if not waiting or now >= end:
                break
            pause = min(max(pause * 2.0, first), top, end - now)
            time.sleep(pause)
        inbox: Inbox = {}
        for j in self._neighbours:
            pending = self._pending[j]
            values = pending.pop(step, None)
            if values is None:
                self._counters[j].lost += 1
            else:
                self._counters[j].received += 1
            inbox[j] = values
            for s in [s for s in pending if s < step]:
                del pending[s]
        self._step = step + 1
        return inbox

    def counters(self) -> dict[int, LinkCounters]:
        """A snapshot of the per-neighbour counters."""
        return {j: c.copy() for j, c in self._counters.items()}

    def drain_measurements(self, sink: Callable[[int, float], None]) -> int:
        """Pass every queued external measurement z_i(step) to ``sink(step, z)``; return how many.

        Needs ``measurements=True``.  A sensor publishes on ``keys.measurement(run, i)`` a
        MEASUREMENT payload with agent id i and one value; its step field is the sensor's own
        sequence number (a sensor does not know the agents' step), so it is not checked against
        the step being collected.  Invalid ones are counted in ``measurement_invalid`` and skipped.
        """
        if self._meas_sub is None:
            raise TransportError("this transport was built without measurements=True")
        taken = 0
        while (sample := self._meas_sub.try_recv()) is not None:
            try:
                msg = codec.decode(
                    sample.payload.to_bytes(),
                    kind=codec.Kind.MEASUREMENT,
                    run=self._run_id,
                    sender=self._agent,
                    step=2**63,  # any sequence number in [0, 2^64)
                    window=2**63,
                )
            except CodecError:
                self.measurement_invalid += 1
                continue
            sink(msg.step, float(msg.values[0]))
            taken += 1
        return taken

    # -- internals -------------------------------------------------------------------------------

    def _drain(self, j: int) -> bool:
        """Take every queued sample of neighbour j; True if j's current-step message is in."""
        sub = self._subs[j]
        pending = self._pending[j]
        c = self._counters[j]
        while (sample := sub.try_recv()) is not None:
            try:
                msg = codec.decode_prediction(
                    sample.payload.to_bytes(),
                    run=self._run_id,
                    sender=j,
                    step=self._step,
                    window=self._window,
                    n=self._n,
                )
            except CodecError:
                c.invalid += 1
                continue
            if msg.step < self._step or msg.step in pending:
                c.late += 1
            else:
                pending[msg.step] = msg.values
        return self._step in pending

    def _expected(self, j: int, now: float) -> bool:
        """Whether j's message can still come: j is alive, or vanished less than the grace ago
        (its token's disappearance can overtake its last messages)."""
        return j in self._alive or now < self._gone_since.get(j, -math.inf) + self._grace

    def _poll_liveliness(self) -> bool:
        """Apply queued liveliness changes; True if any neighbour's state changed."""
        changed = False
        while (sample := self._live_sub.try_recv()) is not None:
            try:
                j = keys.agent_of(str(sample.key_expr), self._run)
            except CodecError:
                continue
            if j not in self._counters:
                continue
            if sample.kind == zenoh.SampleKind.PUT:
                changed |= j not in self._alive
                self._alive.add(j)
                self._gone_since.pop(j, None)
            else:
                if j in self._alive:
                    changed = True
                    self._gone_since[j] = time.monotonic()
                self._alive.discard(j)
        return changed

    # -- shutdown --------------------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare everything (token first, so neighbours stop waiting) and close an owned
        session.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        for name in ("_token", "_pub", "_tel_pub", "_live_sub", "_meas_sub", "_ack_sub"):
            obj = getattr(self, name, None)
            if obj is not None:
                _undeclare(obj)
        for sub in getattr(self, "_subs", {}).values():
            _undeclare(sub)
        if self._own_session:
            self._session.close()

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _undeclare(obj: Any) -> None:
    try:
        obj.undeclare()
    except zenoh.ZError:
        pass  # the session is already closed: nothing left to release
