"""Zenoh transport of a pool: several agents of one process on one session (docs/scaling.md).

Every hosted agent i keeps what a single agent's :class:`ZenohTransport` declares for it, on the
same keys and with the same payloads, so a hosted agent looks no different on the wire: its
prediction publisher (``CongestionControl.BLOCK``), its telemetry advanced publisher with its
cache, its ``ack`` ring subscriber, its ``latest`` queryable (its own last predictions) and its
liveliness token, declared last, after every subscriber of the pool.

The receiving side is ZenohTransport's, over the pool's *remote* neighbours R (the senders of the
hosted agents' links that run in other processes): one subscriber per key of R (no wildcard: a
process then receives only what its agents use), each on a FIFO channel that collect reads, so
no Python code runs on Zenoh's receiving threads for a prediction (a Python callback would take
the GIL there for every sample, and the pool's main thread would wait for it at each of its K
puts: docs/scaling.md), one liveliness subscriber, one neighbour state
machine (:mod:`dat_runtime.transport.neighbours`) for R.  The hosted agents move together, a step
at a time, so their collect of step m waits for the step-m message of every live remote
neighbour of any of them, and the rules (timeouts, liveliness, out of step, asking ``latest``)
decide per remote sender j once for all of j's hosted receivers.  The per-link counters of a
receiver i are then those of j (each receiver would have counted the same events).

Messages between co-hosted agents stay in the process (:mod:`dat_runtime.runtime.pool`): they are
still published on the sender's key for anyone subscribed, but the receiving agents of the pool
take them from memory, never lost, late or invalid, and the fault shim's θ applies to them as to
any link.
"""

from __future__ import annotations

import math
import operator
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import zenoh
import zenoh.ext
from numpy.typing import NDArray

from dat_runtime.errors import CodecError, ConfigError, TransportError
from dat_runtime.transport import codec, keys
from dat_runtime.transport.base import Inbox, LinkCounters
from dat_runtime.transport.ids import span
from dat_runtime.transport.neighbours import ANSWER_DEPTH, Neighbours
from dat_runtime.transport.zenoh_errors import session_gone, undeclare, zenoh_errors
from dat_runtime.transport.zenoh_transport import ZenohTransport

__all__ = ["ACK_POLL", "PooledTransport", "telemetry_payloads"]

ACK_POLL = 0.05  # seconds between two looks at the monitor's receipts while a pool waits for them
# collect looks at the remote neighbours' channels every POLL_MIN s after a look that found
# payloads, and twice as long after each that found none, up to POLL_MAX s
POLL_MIN, POLL_MAX = 0.0002, 0.002

_COUNTS = operator.attrgetter(*LinkCounters.__slots__)


class PooledTransport(ZenohTransport):
    """The hosted agents' entities on one session, and the collect over their remote neighbours
    (module docstring).  ``neighbours``: each hosted agent's neighbour ids."""

    def __init__(
        self,
        session: zenoh.Session,
        *,
        run: str,
        agents: Sequence[int],
        neighbours: Mapping[int, Iterable[int]],
        n: int,
        timeout: float = 5.0,
        window: int = 1024,
        capacity: int = 1024,
        recheck: float = 0.005,
        gone_grace: float = 0.1,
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
        ids = tuple(sorted(set(agents)))
        if not ids:
            raise ConfigError("a pool needs at least one agent")
        if n < 1:
            raise ConfigError(f"n must be >= 1, got {n}")
        if timeout <= 0 or window < 1 or capacity < 1 or telemetry_cache < 1:
            raise ConfigError("timeout must be > 0, window, capacity and telemetry_cache >= 1")
        remote = tuple(sorted({j for i in ids for j in neighbours[i]} - set(ids)))
        self._session = session
        self._own_session = own_session
        self._run = run
        self._run_id = codec.run_id(run)
        self._agent = ids[0]  # names the pool in messages
        self.agents = ids
        self._neighbours = remote
        self._n = n
        self._recheck = float(recheck)
        self._closed = False
        self._rules = Neighbours(
            remote,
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
        self._answers: deque[tuple[int, bytes | None, float]] = deque()
        # collect reads the remote predictions from the subscribers' FIFO channels (:meth:`_pull`);
        # a liveliness change or an answer wakes a waiting collect
        self._wake = threading.Event()
        self._live_queue: deque[zenoh.Sample] = deque()
        self._ask_every = float(ask_every)
        self._hold = bool(hold_when_cut_off)
        # the last steps' prediction buffers of all hosted agents (publish_all), for the queryables
        self._latest: deque[bytes] = deque(maxlen=ANSWER_DEPTH)
        self._acked_of = {i: (0, 0) for i in ids}
        # which hosted agents have a remote neighbour: their publishers must match before the start
        self._needs_match = [i for i in ids if set(neighbours[i]) - set(ids)]
        # the K prediction payloads of a step, made in one buffer: the header of each, then its n
        # values (the layout of codec.encode_prediction)
        self._wire = np.zeros(len(ids), dtype=[("h", codec.HEADER_DTYPE), ("v", "<f8", (n,))])
        h = self._wire["h"]
        h["magic"], h["version"], h["kind"] = codec.MAGIC, codec.VERSION, codec.Kind.PREDICTION
        h["agent"], h["n"], h["run"], h["count"] = ids, n, self._run_id, n
        self._size = self._wire.dtype.itemsize
        self._pubs: dict[int, Any] = {}
        self._tel_pubs: dict[int, Any] = {}
        self._ack_subs: dict[int, Any] = {}
        self._queryables: dict[int, Any] = {}
        self._tokens: dict[int, Any] = {}
        self._subs: dict[int, Any] = {}
        self._meas_sub = None
        self.measurement_invalid = 0
        block = zenoh.CongestionControl.BLOCK
        try:
            with zenoh_errors(TransportError, f"pool {ids[0]}..: declaring Zenoh entities failed"):
                # FIFO channels, read by collect: a Python callback would take the GIL on Zenoh's
                # receiving thread for every sample (module docstring); a full channel holds the
                # receiving thread, the back-pressure BLOCK congestion control intends
                self._subs = {
                    j: session.declare_subscriber(
                        keys.predicted(run, j), zenoh.handlers.FifoChannel(capacity)
                    )
                    for j in remote
                }
                self._live_sub = session.liveliness().declare_subscriber(
                    keys.all_alive(run), self._on_liveliness, history=True
                )
                for i in ids:
                    self._pubs[i] = session.declare_publisher(
                        keys.predicted(run, i), congestion_control=block
                    )
                    self._ack_subs[i] = session.declare_subscriber(
                        keys.ack(run, i), zenoh.handlers.RingChannel(4)
                    )
                    self._tel_pubs[i] = zenoh.ext.declare_advanced_publisher(
                        session,
                        keys.telemetry(run, i),
                        congestion_control=block,
                        cache=zenoh.ext.CacheConfig(
                            max_samples=telemetry_cache,
                            replies_config=zenoh.ext.RepliesConfig(congestion_control=block),
                        ),
                        sample_miss_detection=zenoh.ext.MissDetectionConfig(
                            heartbeat=heartbeat_s, sporadic_heartbeat=None
                        ),
                        publisher_detection=True,
                    )
                for r, i in enumerate(ids):
                    self._queryables[i] = session.declare_queryable(
                        keys.latest(run, i), self._answer_for(r, i)
                    )
                self._pub_list = [self._pubs[i] for i in ids]
                taken = self._hosted_elsewhere()
                if taken:
                    raise ConfigError(
                        f"agents {span(taken)} are already run by another process (their "
                        f"liveliness tokens {keys.all_alive(run)} exist): each agent must be "
                        "hosted by exactly one process"
                    )
                for i in ids:
                    self._tokens[i] = session.liveliness().declare_token(keys.alive(run, i))
        except BaseException:
            self.close()
            raise

    def _hosted_elsewhere(self, timeout: float = 1.0) -> list[int]:
        """The hosted agents whose liveliness token another process already declares (those it
        can reach now: a process started at the same moment, or not yet linked, is not seen)."""
        return sorted(set(self.agents) & _tokens(self._session, self._run, timeout))

    def _tokens_present(self, timeout: float) -> set[int]:
        """The remote neighbours whose liveliness token a (complete) liveliness query finds."""
        return set(self._rules.nb) & _tokens(self._session, self._run, timeout)

    # -- start barrier ---------------------------------------------------------------------------

    def wait_ready(self, timeout: float = 10.0, *, any_neighbour: bool = False) -> None:
        """Block until every remote neighbour (``any_neighbour``: at least one) is alive and the
        prediction publisher of every hosted agent with a remote neighbour has matching
        subscribers.  Raises TransportError on timeout, naming what is missing."""
        end = time.monotonic() + timeout
        unmatched = self._needs_match
        while True:
            self._poll_liveliness()
            alive = self._rules.alive()
            missing = [j for j in self._neighbours if j not in alive]
            # those unmatched at the last look, then all of them again before deciding
            unmatched = [i for i in unmatched if not self._pubs[i].matching_status.matching]
            if not unmatched:
                unmatched = [
                    i for i in self._needs_match if not self._pubs[i].matching_status.matching
                ]
            if any_neighbour:
                enough = not self._neighbours or len(missing) < len(self._neighbours)
            else:
                enough = not missing
            if enough and not unmatched:
                return
            if time.monotonic() >= end:
                raise TransportError(
                    f"agents {span(self.agents)}: not ready after {timeout} s (remote "
                    f"neighbours not seen: {span(missing)}; publishers not matched: "
                    f"{span(unmatched)})"
                )
            time.sleep(0.002)

    # -- per step --------------------------------------------------------------------------------

    def publish_all(self, step: int, predicted: NDArray[np.float64]) -> None:
        """Publish every hosted agent's x̂_i(m+τ|m), ``predicted`` of shape (K, n) in the order of
        :attr:`agents`, each on its own key (one payload each, as a single agent's)."""
        wire = self._wire
        wire["h"]["step"] = step
        wire["v"] = predicted
        data, size = wire.tobytes(), self._size
        self._latest.append(data)  # the queryables cut their agent's payloads out of it
        for r, pub in enumerate(self._pub_list):
            pub.put(data[r * size : (r + 1) * size])

    def publish(self, step: int, predicted: NDArray[np.float64]) -> None:
        """Not for a pool: its agents publish together (:meth:`publish_all`)."""
        raise TransportError("a pool publishes all its agents at once (publish_all)")

    def publish_telemetry_of(self, agent: int, step: int, values: NDArray[np.float64]) -> None:
        """Publish hosted agent ``agent``'s telemetry vector (as ZenohTransport's, on its key)."""
        self._tel_pubs[agent].put(
            codec.encode(codec.Kind.TELEMETRY, self._run_id, agent, step, self._n, values),
            timestamp=self._session.new_timestamp(),
        )

    def publish_telemetry_all(
        self,
        first: int,
        records: NDArray[np.float64],
        tails: NDArray[np.float64],
        links: NDArray[np.float64],
        degree: NDArray[np.int64],
    ) -> None:
        """Publish every hosted agent's telemetry batch from step ``first``
        (:func:`telemetry_payloads`), each on its own key with its own timestamp, as
        :meth:`publish_telemetry_of` would."""
        payloads = telemetry_payloads(
            self._run_id, self.agents, self._n, first, records, tails, links, degree
        )
        stamp, pubs = self._session.new_timestamp, self._tel_pubs
        for i, payload in zip(self.agents, payloads, strict=True):
            pubs[i].put(payload, timestamp=stamp())

    def publish_telemetry(self, step: int, values: NDArray[np.float64]) -> None:
        """Not for a pool: telemetry is per hosted agent (:meth:`publish_telemetry_of`)."""
        raise TransportError("a pool publishes telemetry per agent (publish_telemetry_of)")

    def collect(self, step: int, deadline: float | None = None) -> Inbox:
        """Remote neighbours' step-``step`` predictions (lockstep, or realtime with a deadline):
        :meth:`ZenohTransport.collect`'s rules, decided by the same state machine.  The channels
        are read every ``POLL_MIN`` to ``POLL_MAX`` seconds (:meth:`_pull`) and the payloads found
        decoded together (:meth:`_take_messages`); the rules are ticked when the last
        awaited message is in, on a liveliness change or an answer, at the deadline, and otherwise
        at most every ``recheck`` seconds (a tick looks at every awaited remote neighbour)."""
        if self._closed:
            raise TransportError("collect on a closed transport")
        rules, nb, wake = self._rules, self._rules.nb, self._wake
        rules.begin(step, time.monotonic(), deadline)
        missing = {j for j in self._neighbours if step not in nb[j].pending}
        event, ticked, poll, everyone = True, -math.inf, POLL_MIN, True
        while True:
            # liveliness first, then the queue: a message sent just before its sender's exit is
            # still taken
            event = event or bool(self._live_queue) or bool(self._answers)
            self._poll_liveliness()
            self._take_answers()
            # the first look reads every channel, the later ones only those of the senders still
            # awaited (each channel is in its sender's order: what waits in one whose step-m
            # message is in is for later steps, read by the next collect)
            if items := self._pull(self._subs if everyone else missing):
                missing -= self._take_messages(step, items)
                poll = POLL_MIN
            else:
                poll = min(2 * poll, POLL_MAX)
            everyone = False
            now = time.monotonic()
            late = deadline is not None and now >= deadline
            if event or late or not missing or now - ticked >= self._recheck:
                decision = rules.tick(now, cut_off=self._cut_off())
                self._send(decision.asks)
                if decision.done:
                    break
                event, ticked = False, now
            wait = self._recheck - (now - ticked)
            if deadline is not None:
                wait = min(wait, deadline - now)
            # sleep until the next look at the channels (sooner after one that found payloads),
            # a liveliness change or an answer, or a timer may have run out
            wake.clear()
            if self._live_queue or self._answers:
                continue
            wake.wait(min(max(wait, 0.0), poll))
        return rules.end()

    def _take_messages(self, step: int, items: list[tuple[int, bytes]]) -> set[int]:
        """Feed the payloads ``items`` ((sender, payload) pairs) to the rules, in arrival order,
        decoded together (:func:`codec.decode_predictions`; one that fails a check goes to the
        rules as it came, which count it ``invalid``); returns the senders whose step-``step``
        message is now pending."""
        rules = self._rules
        ok, steps, values = codec.decode_predictions(
            [p for _, p in items],
            [j for j, _ in items],
            run=self._run_id,
            step=step,
            window=2**62,
            n=self._n,
        )
        now = time.monotonic()
        taken: set[int] = set()
        for r, (j, payload) in enumerate(items):
            if ok[r]:
                m = steps[r]
                rules.message_decoded(j, m, values[r], now)
                if m == step:
                    taken.add(j)
            else:
                rules.message(j, payload, now)
        nb = rules.nb
        return {j for j in taken if step in nb[j].pending}

    def collect_into(
        self,
        step: int,
        out: NDArray[np.float64],
        present: NDArray[np.bool_],
        deadline: float | None,
    ) -> None:
        """Collect the remote neighbours' step-``step`` predictions (lockstep, or realtime with a
        deadline) into ``out`` (R, n) in the order of :attr:`neighbours`; ``present`` (R,) says
        which arrived."""
        inbox = self.collect(step, deadline)
        got = [inbox[j] for j in self._neighbours]
        present[:] = [x is not None for x in got]
        if got:
            out[present] = [x for x in got if x is not None] or np.empty((0, out.shape[1]))

    # -- the monitor's receipts ------------------------------------------------------------------

    def acknowledged_of(self, agent: int, first: int = 0) -> int:
        """As :meth:`ZenohTransport.acknowledged`, for hosted agent ``agent``."""
        sub = self._ack_subs[agent]
        while (sample := sub.try_recv()) is not None:
            try:
                msg = codec.decode(
                    sample.payload.to_bytes(),
                    kind=codec.Kind.ACK,
                    run=self._run_id,
                    sender=agent,
                    step=2**63,
                    window=2**63,
                    n=self._n,
                )
            except CodecError:
                continue
            self._acked_of[agent] = (int(msg.values[0]), msg.step)
        begin, end = self._acked_of[agent]
        return max(0, end - first) if begin <= first else 0

    def acknowledged(self, first: int = 0) -> int:
        """The fewest steps the monitor holds of any hosted agent."""
        return min(self.acknowledged_of(i, first) for i in self.agents)

    def wait_acknowledged(self, steps: int, timeout: float, first: int = 0) -> int:
        """Wait until the monitor holds ``steps`` steps from step ``first`` on of every hosted
        agent, at most ``timeout`` s; returns the fewest it holds of any.  The acks are read every
        ``ACK_POLL`` seconds, only those of the agents not yet held in full, and then all again
        before returning (a pool has many agents; this process's cores are shared with the
        monitor it waits for)."""
        end = time.monotonic() + timeout
        left = list(self.agents)
        while True:
            left = [i for i in left if self.acknowledged_of(i, first) < steps]
            if not left:
                left = [i for i in self.agents if self.acknowledged_of(i, first) < steps]
                if not left:
                    break
            if time.monotonic() >= end:
                break
            time.sleep(ACK_POLL)
        return min(self.acknowledged(first), steps)

    def counter_table(self) -> NDArray[np.int64]:
        """The per-sender counters (:class:`LinkCounters`' fields, in their order), one row per
        remote neighbour in the order of :attr:`neighbours`: shape (R, 8)."""
        nb = self._rules.nb
        rows = [_COUNTS(nb[j].counters) for j in self._neighbours]
        return np.asarray(rows, dtype=np.int64).reshape(len(rows), len(LinkCounters.__slots__))

    # -- internals -------------------------------------------------------------------------------

    def _pull(self, senders: Iterable[int]) -> list[tuple[int, bytes]]:
        """Every payload waiting in the channels of the remote neighbours ``senders``, as
        (sender, payload), each sender's in its order."""
        items, subs = [], self._subs
        for j in senders:
            sub = subs[j]
            while (sample := sub.try_recv()) is not None:
                items.append((j, sample.payload.to_bytes()))
        return items

    def _wake_collect(self) -> None:
        self._wake.set()

    def _answer_for(self, row: int, agent: int) -> Any:
        """The ``latest`` queryable's callback of hosted agent ``agent`` (row ``row``): its last
        prediction payloads, oldest first."""
        latest, key = self._latest, keys.latest(self._run, agent)
        begin, end = row * self._size, (row + 1) * self._size

        def answer(query: zenoh.Query) -> None:  # a Zenoh thread
            with session_gone():
                for data in list(latest):
                    query.reply(key, data[begin:end])

        return answer

    def close(self) -> None:
        """Undeclare everything (tokens first, so neighbours stop waiting) and close an owned
        session.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        undeclare(*getattr(self, "_tokens", {}).values())
        for name in ("_queryables", "_pubs", "_tel_pubs", "_ack_subs", "_subs"):
            undeclare(*getattr(self, name, {}).values())
        undeclare(getattr(self, "_live_sub", None))
        if self._own_session:
            self._session.close()


def telemetry_payloads(
    run_id: int,
    agents: Sequence[int],
    n: int,
    first: int,
    records: NDArray[np.float64],
    tails: NDArray[np.float64],
    links: NDArray[np.float64],
    degree: NDArray[np.int64],
) -> list[bytes]:
    """The telemetry payloads of K agents for the B steps from ``first`` (the layout of
    :mod:`dat_runtime.runtime.telemetry`), built in one buffer: agent r's is
    ``codec.encode(TELEMETRY, run_id, agents[r], first, n, values_r)`` with ``values_r`` its B
    records ``records[:, r]`` (B, K, w), its counters ``tails[r]`` (K, 5) and the rows of
    ``links`` (L, 3) of its ``degree[r]`` links (the links are sorted by receiver)."""
    b, k, w = records.shape
    degree = np.asarray(degree, dtype=np.int64)
    words = 5  # the 40-byte header, in 8-byte words
    count = b * w + tails.shape[1] + links.shape[1] * degree
    size = words + count
    offset = np.concatenate([[0], np.cumsum(size)[:-1]])
    buf = np.empty(int(size.sum()), dtype=np.int64)  # bit patterns: NaN payloads stay as they are
    head = np.zeros(k, dtype=codec.HEADER_DTYPE)
    head["magic"], head["version"], head["kind"] = codec.MAGIC, codec.VERSION, codec.Kind.TELEMETRY
    head["agent"], head["n"], head["run"], head["step"], head["count"] = (
        agents,
        n,
        run_id,
        first,
        count,
    )
    cols = np.arange(words)
    buf[(offset[:, None] + cols).ravel()] = head.view(np.int64)
    body = offset[:, None] + words + np.arange(b * w)
    buf[body.ravel()] = (
        np.ascontiguousarray(records.transpose(1, 0, 2), dtype="<f8").view(np.int64).ravel()
    )
    tail = offset[:, None] + words + b * w + np.arange(tails.shape[1])
    buf[tail.ravel()] = np.ascontiguousarray(tails, dtype="<f8").view(np.int64).ravel()
    if len(links):
        receiver = np.repeat(np.arange(k), degree)
        within = np.arange(len(links)) - np.repeat(np.cumsum(degree) - degree, degree)
        start = offset[receiver] + words + b * w + tails.shape[1] + links.shape[1] * within
        place = start[:, None] + np.arange(links.shape[1])
        buf[place.ravel()] = np.ascontiguousarray(links, dtype="<f8").view(np.int64).ravel()
    data = buf.tobytes()
    return [data[8 * o : 8 * (o + z)] for o, z in zip(offset.tolist(), size.tolist(), strict=True)]


def _tokens(session: zenoh.Session, run: str, timeout: float) -> set[int]:
    """The agents whose liveliness token a liveliness query finds within ``timeout`` seconds.

    The replies go to a callback and the wait is bounded here, never by iterating a reply
    channel (which can hold the query past its timeout when hundreds of tokens answer).
    """
    found: set[int] = set()
    done = threading.Event()

    def on_reply(reply: zenoh.Reply) -> None:  # a Zenoh thread
        if reply.ok is None:
            return
        try:
            found.add(keys.agent_of(str(reply.ok.key_expr), run))
        except CodecError:
            pass

    with session_gone():  # the session is closing
        session.liveliness().get(
            keys.all_alive(run), zenoh.handlers.Callback(on_reply, done.set), timeout=timeout
        )
        done.wait(timeout + 1.0)
    return set(found)
