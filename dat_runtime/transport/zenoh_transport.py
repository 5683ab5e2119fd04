"""Zenoh transport: one agent's publisher, neighbour subscribers and liveliness (docs/design.md §4).

Per agent i, on the keys of :mod:`dat_runtime.transport.keys`:

- subscribers on each neighbour's ``predicted`` key, declared first, whose callback queues the
  payload and wakes :meth:`ZenohTransport.collect` (no polling: it sleeps until a message, a
  liveliness change or an answer arrives, or until a periodic re-check);
- a liveliness subscriber on ``dat/<run>/alive/*`` (with history), queued and waking the same way;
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

The neighbour rules below are decided by :mod:`dat_runtime.transport.neighbours`, a pure state
machine (events with their time in, decisions and queries out); this class feeds it what the
subscribers, the liveliness subscriber and the queries bring, and sends the queries it asks for.

``collect(m)`` (lockstep) takes what was queued and waits, woken by each arrival, until every live
neighbour's step-m message is in.  A neighbour whose token disappears (process exit,
SIGKILL: ~ms; a hung process or a cut link: after the session lease) or that stays silent for
``timeout`` seconds is given up on for this step and counted as ``lost``.  After a token disappears
its sender is still waited for during ``gone_grace`` seconds (once per disappearance): the token's
removal can overtake the last messages the neighbour sent before closing.  Messages for later
steps are kept for their step; messages for closed steps are counted as ``late``; payloads that
fail validation (including a step more than ``window`` away) as ``invalid``.
``collect(m, deadline=t)`` (realtime) waits at most until
``time.monotonic() >= t``; whatever is missing then is lost.

A neighbour that vanished (lockstep, ``vanished_wait`` > 0): one whose token disappears before its
message for the run's last step (``final_step``) was heard is still waited for until
``vanished_wait`` seconds after it vanished, once per disappearance, as a supervisor may be
restarting it.  Meanwhile this agent holds, and so do its neighbours, which wait for it: the whole
network stays at the step of the failure, and the restarted agent rejoins a run that is still
together.  Otherwise the part of the network beyond the failed agent (with no other path to the
rest) would run on alone through the rest of the run, a restarted agent would find it finished, and
the two parts would track the averages of their own references.

Falling out of step and back in (lockstep).  Two neighbours wait for each other as above only while
they are *in step*.  A neighbour falls out of step when its message for a step was lost while its
token was gone, and when its token reappears after being gone (a restarted process starts out of
step with everyone, ``rejoin``); a live neighbour that timed out stays in step.
While j is out of step, i keeps its newest step s_j heard from j (from any valid message, even
one too far ahead to keep, or from j's answer to a query, below) and at step m:

- j's step-m message is there: i takes it, and j is in step again if it came on j's prediction
  key (not from an answer, below, which says nothing about the route from j) and no later step
  was heard from j (a message kept from before an outage proves nothing);
- s_j ≥ m: j is at or past step m, and its step-m message, put before its later ones, is not
  coming on its key (lost in the outage, or sent before this process existed): i does not wait,
  except, when s_j < m + 4, for j's answer (below), which holds the message if j still has it:
  for a complete answer to a query asked since i learnt s_j ≥ m, at most 5 ``ask_every`` from
  then (not from the start of the collect, which may have waited through the whole outage);
- otherwise (j is behind, or not heard from since it came back): i waits while j makes progress,
  at most ``timeout`` seconds since its last message (or since it came back), so a neighbour
  catching up is waited for and a silent one is not waited for again and again.

So after an outage the agents that ran ahead wait, and those behind run up to them without
waiting for messages that were never delivered; then all are in step again.  The rule for
*in-step* neighbours is unchanged, so messages for future steps that arrive out of order are still
kept and their step still waited for.  Each agent answers queries on ``keys.latest`` with its
newest prediction payloads (the last 4); i asks j when j comes back and every ``ask_every``
seconds while it waits for j out of step (never in step: the ordinary path is unchanged), so a
message put while a route was down (a reconnection, a restarted router) is recovered (counted
``recovered``; its copy arriving later on the key is not counted ``late``) and a neighbour's step
is learnt even when it sends nothing new because it waits for i.  An in-step j whose (late)
answer shows a step two or more ahead has given up on i (in-step neighbours are at most one step
apart): it is out of step from then on.
``newest_steps()`` asks every neighbour at once: how a restarted agent learns the current step.

``hold_when_cut_off`` (for client sessions, which reach everyone through a router): when this
session has no router at all, a neighbour whose token vanished is not taken for gone (it vanished
because *this* agent is cut off, e.g. the router restarts or this host's link is down) and is
waited for as if it were live and silent, also during ``timeout`` seconds after the router is
back (the tokens come back a moment after it, or after their owners' own reconnection, which each
client retries with its own back-off).  In peer mode a vanished token cannot be told apart from
a lost link, so there it always means gone.

Back-pressure: predictions wait in a bounded queue (``capacity`` per neighbour) until the next
``collect`` takes them; a full queue blocks the Zenoh thread that delivers (as a full FIFO channel
does), and publishers BLOCK.  A transport left open without collecting will, after ``capacity``
steps plus what the socket buffers hold, stall its neighbours' publishers; close it when the agent
stops.

Processes: never ``fork`` after ``import zenoh`` (a forked child hangs in ``zenoh.open``:
docs/runtime.md, "Platform facts"); start agents with :mod:`subprocess` or the ``spawn`` start
method.  Always ``close()`` (or use ``with``).

Peer mode needs a direct link between neighbours: peers do not forward for each other.  Zenoh's
gossip (on by default) makes those links by itself once every peer knows one common peer
(a chain 0 ← 1 ← 2 is enough for 0 and 2 to exchange; with gossip off they never see each
other).  Otherwise give each agent a ``listen`` endpoint and let it ``connect`` to its
neighbours', or connect every agent to a router (a Python session in router mode works).
"""

from __future__ import annotations

import json
import queue
import time
from collections import deque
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
from dat_runtime.transport.neighbours import ANSWER_DEPTH, Ask, Neighbours
from dat_runtime.transport.zenoh_errors import session_gone, undeclare, zenoh_errors

__all__ = [
    "Mode",
    "make_config",
    "ZenohTransport",
]

Mode = Literal["peer", "client", "router"]


def direct(callback: Callable[[zenoh.Sample], None]) -> zenoh.handlers.Callback:
    """``callback`` run on the Zenoh thread that receives the sample.

    A bare Python callable given to a subscriber runs, by zenoh-python's default, on a Python
    thread of its own fed by a channel: one thread per subscriber, woken (a futex, a context
    switch, the GIL taken) for every sample.  A prediction callback only queues the payload, so
    it runs directly on the receiving thread.  (A pool, which waits for a hundred remote
    neighbours, reads FIFO channels instead and runs no Python code on Zenoh's threads at all:
    :mod:`.pooled`, docs/scaling.md.)  A callback given here must not call
    into Zenoh (a reply or a put could block the thread that delivers its own answers); the
    back-pressure of a full inbox then holds the receiving thread itself, as BLOCK congestion
    control intends.
    """
    return zenoh.handlers.Callback(callback, indirect=False)


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    with zenoh_errors(ConfigError, f"zenoh config {key} = {value!r}"):
        config.insert_json5(key, json.dumps(value))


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
    shm_optimization: bool | None = None,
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
    - ``shm_optimization``: Zenoh's copying of payloads ≥ 3 KB into a shared-memory pool for
      processes on one host.  None turns it off without a config file and keeps the file's setting
      with one: our payloads are a few KB at most (a batch of n = 100 telemetry is 8 KB), and the
      16 MiB pool would add 16 MB to each process's resident memory.
    - ``options``: any further ``{"path/in/config": value}`` pairs (values as Python objects).

    Raises ConfigError for invalid values (Zenoh rejects unknown keys).
    """
    if mode not in ("peer", "client", "router", None):
        raise ConfigError(f"zenoh mode must be peer, client or router, got {mode!r}")
    if config_file is not None:
        with zenoh_errors(ConfigError, f"zenoh config file {config_file}"):
            config = zenoh.Config.from_file(str(config_file))
    else:
        config = zenoh.Config()
    if mode is None:
        mode = json.loads(config.get_json("mode")) or "peer"  # null: the file does not say
    _insert(config, "mode", mode)
    if multicast_scouting is None and config_file is None:
        multicast_scouting = False
    if multicast_scouting is not None:
        _insert(config, "scouting/multicast/enabled", bool(multicast_scouting))
    if shm_optimization is None and config_file is None:
        shm_optimization = False
    if shm_optimization is not None:
        _insert(config, "transport/shared_memory/transport_optimization/enabled", shm_optimization)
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
        recheck: float = 0.005,
        gone_grace: float = 0.1,
        measurements: bool = False,
        own_session: bool = False,
        telemetry_cache: int = 1024,
        heartbeat_s: float = 0.5,
        rejoin: bool = False,
        ask_every: float = 0.2,
        hold_when_cut_off: bool = False,
        final_step: int | None = None,
        vanished_wait: float = 0.0,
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
        self._recheck = float(recheck)  # the longest collect sleeps between looks at its timers
        self._closed = False
        # the neighbour rules (:mod:`dat_runtime.transport.neighbours`): this class feeds them the
        # events and carries out their actions
        self._rules = Neighbours(
            nb,
            run_id=self._run_id,
            n=n,
            now=time.monotonic(),
            timeout=timeout,
            window=window,
            gone_grace=gone_grace,
            ask_every=ask_every,
            rejoin=rejoin,
            hold_when_cut_off=hold_when_cut_off,
            final_step=final_step,
            vanished_wait=vanished_wait,
        )
        # the rules' per-neighbour counters, the same objects for the transport's life
        self._counters = {j: s.counters for j, s in self._rules.nb.items()}
        # (j, payload or None: the answer is complete, when the query was asked), filled by the
        # query callbacks
        self._answers: deque[tuple[int, bytes | None, float]] = deque()
        # (j, payload) of each prediction, queued by the subscribers' callbacks (Zenoh threads), and
        # None for a liveliness change or an answer (kept apart): collect sleeps on this queue
        self._inbox: queue.SimpleQueue[tuple[int, bytes] | None] = queue.SimpleQueue()
        self._live_queue: deque[zenoh.Sample] = deque()
        self._inbox_cap = capacity * max(1, len(nb))
        self._ask_every = float(ask_every)
        self._hold = bool(hold_when_cut_off)
        # the newest prediction payloads put, for the queryable: a few, so a neighbour one step
        # behind also gets the message for its step (both may have been put during an outage)
        self._latest: deque[bytes] = deque(maxlen=ANSWER_DEPTH)
        self._queryable: Any = None
        self._meas_sub: Any = None
        self.measurement_invalid = 0  # measurement payloads that failed validation
        self._acked = (0, 0)  # the monitor holds steps [begin, end) of this agent
        fifo = zenoh.handlers.FifoChannel
        block = zenoh.CongestionControl.BLOCK
        try:
            with zenoh_errors(TransportError, f"agent {agent}: declaring Zenoh entities failed"):
                self._subs = {
                    j: session.declare_subscriber(
                        keys.predicted(run, j), direct(self._on_prediction(j))
                    )
                    for j in nb
                }
                if measurements:
                    self._meas_sub = session.declare_subscriber(
                        keys.measurement(run, agent), fifo(capacity)
                    )
                self._live_sub = session.liveliness().declare_subscriber(
                    keys.all_alive(run), self._on_liveliness, history=True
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
                self._latest_key = keys.latest(run, agent)
                self._queryable = session.declare_queryable(self._latest_key, self._answer)
                self._token = session.liveliness().declare_token(keys.alive(run, agent))
        except TransportError:
            self.close()
            raise

    @classmethod
    def open(cls, config: zenoh.Config, **kwargs: Any) -> ZenohTransport:
        """Open a session from ``config`` and build a transport owning it (closed by ``close``).

        Keyword arguments are those of the constructor (``run``, ``agent``, ``neighbours``,
        ``n``, ...).
        """
        with zenoh_errors(TransportError, "opening the Zenoh session failed"):
            session = zenoh.open(config)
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

    @property
    def timeout(self) -> float:
        """How long a live but silent neighbour is waited for (lockstep), in seconds."""
        return self._rules.timeout

    def alive(self) -> frozenset[int]:
        """Neighbours whose liveliness token is currently seen."""
        self._poll_liveliness()
        return self._rules.alive()

    # -- start barrier ---------------------------------------------------------------------------

    def wait_ready(self, timeout: float = 10.0, *, any_neighbour: bool = False) -> None:
        """Block until every neighbour (``any_neighbour``: at least one, as for a restarted
        agent whose other neighbours may be down too) is alive and the publisher has matching
        subscribers.

        Raises TransportError on timeout, naming the missing neighbours.
        """
        end = time.monotonic() + timeout
        while True:
            self._poll_liveliness()
            alive = self._rules.alive()
            missing = [j for j in self._neighbours if j not in alive]
            matching = not self._neighbours or self._pub.matching_status.matching
            enough = len(missing) < len(self._neighbours) if any_neighbour else not missing
            if enough and matching:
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

    def acknowledged(self, first: int = 0) -> int:
        """How many of this agent's steps from step ``first`` on, without a gap, the monitor last
        said it holds (its ack names the newest run of consecutive steps it holds; ``first`` > 0:
        a restarted agent's own steps, after the gap its predecessor left)."""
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
            self._acked = (int(msg.values[0]), msg.step)  # one key, one sender: in order
        begin, end = self._acked
        return max(0, end - first) if begin <= first else 0

    def wait_acknowledged(self, steps: int, timeout: float, first: int = 0) -> int:
        """Wait until the monitor holds this agent's ``steps`` steps from step ``first`` on, at
        most ``timeout`` s; returns how many of them it holds (the agent's telemetry cache serves
        a restarted monitor meanwhile)."""
        end = time.monotonic() + timeout
        while self.acknowledged(first) < steps and time.monotonic() < end:
            time.sleep(0.01)
        return min(self.acknowledged(first), steps)

    # -- per step --------------------------------------------------------------------------------

    def publish(self, step: int, predicted: NDArray[np.float64]) -> None:
        """Publish x̂_i(m+τ|m), shape (n,), for step ``step``."""
        if np.shape(predicted) != (self._n,):
            shape = np.shape(predicted)
            raise TransportError(f"prediction of shape {shape}, expected ({self._n},)")
        payload = codec.encode_prediction(self._run_id, self._agent, step, predicted)
        self._latest.append(payload)
        self._pub.put(payload)

    def publish_telemetry(self, step: int, values: NDArray[np.float64]) -> None:
        """Publish a telemetry vector (any length) for the monitor, with a timestamp (a restarted
        monitor tells by it what it recovered from the cache).

        Only telemetry is stamped: ``timestamping/enabled`` would stamp every prediction too, a
        cost on every step (the advanced publisher needs neither: it numbers its samples).
        """
        self._tel_pub.put(
            codec.encode(codec.Kind.TELEMETRY, self._run_id, self._agent, step, self._n, values),
            timestamp=self._session.new_timestamp(),
        )

    def collect(self, step: int, deadline: float | None = None) -> Inbox:
        """Neighbours' step-``step`` predictions (lockstep, or realtime with a deadline)."""
        if self._closed:
            raise TransportError("collect on a closed transport")
        rules = self._rules
        rules.begin(step, time.monotonic(), deadline)
        while True:
            # liveliness first, then the queues: a message sent just before its sender's exit
            # is still taken
            self._poll_liveliness()
            self._take_answers()
            self._drain()
            now = time.monotonic()
            decision = rules.tick(now, cut_off=self._cut_off())
            self._send(decision.asks)
            if decision.done:
                break
            wait = self._recheck
            if deadline is not None:
                wait = min(wait, deadline - now)
            try:  # until something arrives (or a timer may have run out)
                item = self._inbox.get(timeout=max(wait, 0.0))
            except queue.Empty:
                continue
            if item is not None:
                rules.message(*item, time.monotonic())
        return rules.end()

    def newest_steps(self, timeout: float = 2.0) -> dict[int, int]:
        """Ask every live neighbour for its newest predictions and wait for the whole answers;
        {j: its newest step} of those that answered within ``timeout`` seconds (a restarted agent
        learns the current step from this).  The answers are kept as received messages for their
        step (see :meth:`start_at`)."""
        end = time.monotonic() + timeout
        answered: dict[int, int] = {}
        # the tokens there now, from a complete liveliness query: the subscriber's history may
        # still be coming in, and a neighbour not yet seen alive would not be asked (a rejoining
        # agent would then miss the one far behind, which waits for it, and start far ahead)
        asked_at = time.monotonic()
        present = self._tokens_present(min(1.0, timeout))
        while True:
            self._poll_liveliness()
            now = time.monotonic()
            alive, nb = self._rules.alive(), self._rules.nb
            live = [
                j
                for j in self._neighbours
                if j in alive or (j in present and nb[j].vanished_at < asked_at)
            ]
            missing = [j for j in live if j not in answered]
            if (live and not missing) or now >= end:
                return {j: answered[j] for j in live if j in answered}
            wait = max(0.05, min(1.0, end - now))
            queries = {
                j: self._session.get(
                    keys.latest(self._run, j),
                    consolidation=zenoh.ConsolidationMode.NONE,
                    timeout=wait,
                )
                for j in missing
            }
            for j, replies in queries.items():
                for reply in replies:  # until the query is complete (all replies, or timeout)
                    if reply.ok is None:
                        continue
                    self._rules.answer(j, reply.ok.payload.to_bytes(), time.monotonic())
                    newest = nb[j].newest
                    if newest is not None:
                        answered[j] = newest
            if missing and not any(j in answered for j in missing):
                time.sleep(0.01)

    def _tokens_present(self, timeout: float) -> set[int]:
        """The neighbours whose liveliness token a (complete) liveliness query finds."""
        found: set[int] = set()
        with session_gone():  # the session is closing
            replies = self._session.liveliness().get(keys.all_alive(self._run), timeout=timeout)
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    j = keys.agent_of(str(reply.ok.key_expr), self._run)
                except CodecError:
                    continue
                if j in self._rules.nb:
                    found.add(j)
        return found

    def start_at(self, step: int) -> None:
        """The next ``collect`` is for ``step`` (a rejoining agent that does not start at 0):
        messages are validated against it from now on, and the neighbours' answers to
        :meth:`newest_steps` are kept for their step if it is near."""
        self._rules.start_at(step)

    def counters(self) -> dict[int, LinkCounters]:
        """A snapshot of the per-neighbour counters."""
        return self._rules.counters()

    def counters_view(self) -> Mapping[int, LinkCounters]:
        """The per-neighbour counters themselves (:meth:`Transport.counters_view`)."""
        return self._counters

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

    def _on_prediction(self, j: int) -> Callable[[zenoh.Sample], None]:
        """The callback of j's prediction subscriber (runs on a Zenoh thread)."""
        inbox, cap = self._inbox, self._inbox_cap

        def on_sample(sample: zenoh.Sample) -> None:
            while inbox.qsize() >= cap and not self._closed:
                time.sleep(0.001)  # back-pressure: hold the delivering thread until collect takes
            inbox.put((j, sample.payload.to_bytes()))

        return on_sample

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        self._live_queue.append(sample)
        self._wake_collect()

    def _wake_collect(self) -> None:
        """Wake a sleeping :meth:`collect` (a liveliness change or an answer is queued)."""
        self._inbox.put(None)

    def _drain(self) -> None:
        """Take every queued prediction, in arrival order."""
        inbox, rules = self._inbox, self._rules
        for _ in range(inbox.qsize()):  # one consumer: all of these are there
            item = inbox.get_nowait()
            if item is not None:
                rules.message(*item, time.monotonic())

    def _cut_off(self) -> bool:
        """Whether this session has no router now (asked only with ``hold_when_cut_off``)."""
        return self._hold and not self._session.info.routers_zid()

    def _send(self, asks: Iterable[Ask]) -> None:
        for ask in asks:
            self._ask(ask.j, ask.asked)

    def _ask(self, j: int, asked: float) -> None:
        """Ask j for its newest predictions; they arrive through ``_answers``, then, once the
        query is complete and if j replied, ``(j, None, asked)``."""
        answers, wake = self._answers, self._wake_collect
        replied = False

        def on_reply(reply: zenoh.Reply) -> None:
            nonlocal replied
            if reply.ok is not None:
                replied = True
                answers.append((j, reply.ok.payload.to_bytes(), asked))
                wake()

        def on_done() -> None:  # called after the last reply (or the timeout)
            if replied:  # no reply: no route to j's queryable yet, or j is gone
                answers.append((j, None, asked))
                wake()

        with session_gone():  # the session is closing: nothing to ask any more
            self._session.get(
                keys.latest(self._run, j),
                zenoh.handlers.Callback(on_reply, on_done),
                consolidation=zenoh.ConsolidationMode.NONE,  # every payload, not the newest
                timeout=max(1.0, 5 * self._ask_every),
            )

    def _answer(self, query: zenoh.Query) -> None:
        """Queryable callback (a Zenoh thread): reply with the newest predictions put, if any."""
        with session_gone():  # the querier or this session went away
            for payload in list(self._latest):
                query.reply(self._latest_key, payload)

    def _take_answers(self) -> None:
        answers, rules = self._answers, self._rules
        while answers:
            j, payload, asked = answers.popleft()
            if payload is None:  # j's whole answer to the query asked then is in
                rules.answer_complete(j, asked)
            else:
                rules.answer(j, payload, time.monotonic())

    def _poll_liveliness(self) -> None:
        """Apply queued liveliness changes."""
        queue, rules = self._live_queue, self._rules
        while queue:
            sample = queue.popleft()
            try:
                j = keys.agent_of(str(sample.key_expr), self._run)
            except CodecError:
                continue
            if j not in rules.nb:
                continue
            if sample.kind == zenoh.SampleKind.PUT:
                self._send(rules.token_back(j, time.monotonic()))
            else:
                rules.token_gone(j, time.monotonic(), cut_off=self._cut_off())

    # -- shutdown --------------------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare everything (token first, so neighbours stop waiting) and close an owned
        session.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        names = ("_token", "_queryable", "_pub", "_tel_pub", "_live_sub", "_meas_sub", "_ack_sub")
        undeclare(*(getattr(self, name, None) for name in names))
        undeclare(*getattr(self, "_subs", {}).values())
        if self._own_session:
            self._session.close()

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
