"""The neighbour rules of one agent's collect, as a pure state machine (docs/runtime.md).

No sockets, no clock, no threads: the transport (:mod:`dat_runtime.transport.zenoh_transport`)
feeds in events with the time they happened (``now``, in ``time.monotonic()`` seconds) and
carries out the actions that come back.  The rules are stated case by case in that module's
docstring; this module is where they are decided.

Events:

- :meth:`Neighbours.token_back` / :meth:`Neighbours.token_gone`: j's liveliness token appears or
  disappears;
- :meth:`Neighbours.message`: a payload on j's prediction key;
- :meth:`Neighbours.answer` / :meth:`Neighbours.answer_complete`: one payload of j's answer to a
  query on its ``latest`` key, and the end of a whole answer (j replied, then the query ended);
- :meth:`Neighbours.begin`, :meth:`Neighbours.tick`, :meth:`Neighbours.end`: a collect for step m
  starts, time passes (after every batch of events), the collect ends.

Decisions and actions: ``tick`` returns a :class:`Decision`: which neighbours are still waited
for, which were given up on for step m at this tick, the :class:`Ask` actions (query j's
``latest`` key) and whether the collect is done; ``token_back`` may return an ``Ask``; ``end``
returns the inbox and counts each neighbour's step-m message as received or lost.

One neighbour's state is one :class:`Neighbour`.  The predicates (:meth:`Neighbours.waits_for`
and those under it) read state and change nothing; every change is made by an event.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from dat_runtime.errors import CodecError
from dat_runtime.transport import codec
from dat_runtime.transport.base import Inbox, LinkCounters

__all__ = ["ANSWER_DEPTH", "ANSWER_WAIT", "Ask", "Decision", "Neighbour", "Neighbours"]

ANSWER_DEPTH = 4  # predictions an agent's answer holds: its last ones
ANSWER_WAIT = 5  # an answer that may hold a lost message is waited for this many ask_every
_FROM_ANSWERS = 64  # steps lately taken from answers whose copies on the key may still come


@dataclass(frozen=True, slots=True)
class Ask:
    """Query j's ``latest`` key; report its replies with :meth:`Neighbours.answer` and, if j
    replied, the end of the query with ``answer_complete(j, asked)``."""

    j: int
    asked: float  # when it was asked (the time of the event that asked)


@dataclass(frozen=True, slots=True)
class Decision:
    """What a collect does after one tick."""

    waiting: tuple[int, ...]  # neighbours whose step-m message is still waited for
    gave_up: tuple[int, ...]  # neighbours given up on for step m at this tick (message not in)
    asks: tuple[Ask, ...]  # queries to send now
    done: bool  # nobody is waited for, or the realtime deadline has passed


@dataclass(slots=True)
class Neighbour:
    """What this agent knows about one neighbour j."""

    in_step: bool  # see "Falling out of step and back in"
    heard: float  # when j was last heard from on its key (or came back)
    counters: LinkCounters = field(default_factory=LinkCounters)
    pending: dict[int, NDArray[np.float64]] = field(default_factory=dict)  # kept for their step
    alive: bool = False  # its token is seen now
    seen: bool = False  # its token was seen at least once
    gone_since: float | None = None  # when its token disappeared, until it is back
    vanished_at: float = -math.inf  # when its token was last seen to vanish
    newest: int | None = None  # the newest step heard from j since it last left step
    asked: float = -math.inf  # when j was last asked for its newest predictions
    # when the newest query j answered in full was asked (not when the answer came in: an answer
    # to an older query may arrive after a newer one is asked)
    answered_at: float = -math.inf
    past_at: float = -math.inf  # when j was first seen at or past the step being collected
    past_in: int = -1  # the collect ``past_at`` belongs to (Neighbours' count of collects)
    finished: bool = False  # its message for the run's last step was heard
    recovered: set[int] = field(default_factory=set)  # pending steps that came from answers
    from_answers: deque[int] = field(default_factory=lambda: deque(maxlen=_FROM_ANSWERS))
    last_answers: deque[bytes] = field(default_factory=lambda: deque(maxlen=ANSWER_DEPTH))

    def leave_step(self) -> None:
        """j is out of step from now on; what was heard from it in step says nothing then."""
        if self.in_step:
            self.in_step = False
            self.newest = None


class Neighbours:
    """The state of every neighbour of one agent and the rules of its collect."""

    def __init__(
        self,
        neighbours: Iterable[int],
        *,
        run_id: int,
        n: int,
        now: float,
        timeout: float,
        window: int = 1024,
        gone_grace: float = 0.1,
        ask_every: float = 0.2,
        rejoin: bool = False,
        hold_when_cut_off: bool = False,
        final_step: int | None = None,
        vanished_wait: float = 0.0,
        reconnect_grace: float | None = None,
    ) -> None:
        self._run_id = run_id
        self._n = n
        self.timeout = float(timeout)
        self._window = window
        self._grace = float(gone_grace)
        self._ask_every = float(ask_every)
        self._hold = bool(hold_when_cut_off)
        self._final_step = final_step  # the run's last step: a neighbour heard at it is done
        self._vanished_wait = float(vanished_wait)
        # a client just reconnected to its router: its neighbours' tokens come back a moment
        # after the router does, or after their own reconnection, which each client retries with
        # its own back-off; by default as long as a live, silent neighbour is waited for
        self._reconnect_grace = self.timeout if reconnect_grace is None else float(reconnect_grace)
        self.nb: dict[int, Neighbour] = {
            j: Neighbour(in_step=not rejoin, heard=now) for j in sorted(set(neighbours))
        }
        self.step = 0  # the step messages are validated against; the step being collected
        self.lockstep = True  # the current collect has no deadline
        self._cut_off_at = -math.inf  # when this session was last seen without a router
        self._start = now  # when the current collect began
        self._collects = 0  # collects begun
        self._deadline: float | None = None
        self._waiting: tuple[int, ...] = ()

    # -- reading ---------------------------------------------------------------------------------

    def alive(self) -> frozenset[int]:
        """Neighbours whose token is seen now."""
        return frozenset(j for j, s in self.nb.items() if s.alive)

    def counters(self) -> dict[int, LinkCounters]:
        """A snapshot of the per-neighbour counters."""
        return {j: s.counters.copy() for j, s in self.nb.items()}

    def waits_for(self, j: int, now: float, *, cut_off: bool = False) -> bool:
        """Whether the collect still waits for j's step-m message (see "out of step"); the
        message itself is not there.  ``cut_off``: this session has no router now."""
        s = self.nb[j]
        if s.in_step:
            return self.expected(j, now, cut_off=cut_off) and now < self._start + self.timeout
        if s.newest is not None and s.newest >= self.step:
            # j is at or past this step: its message is not coming on its key.  If j is only
            # just past it, the message may have been put while the route was down, and j's answer
            # (its last few payloads) holds it: wait for an answer to a query asked since j was
            # first seen past it (not since the start of the collect: that can have begun long
            # before, during the outage that lost the message), briefly
            if s.newest - self.step >= ANSWER_DEPTH:
                return False
            # (not seen past it by a tick of this collect yet: from now)
            since = s.past_at if s.past_in == self._collects else now
            return s.answered_at < since and now < since + ANSWER_WAIT * self._ask_every
        return self.expected(j, now, cut_off=cut_off) and now < s.heard + self.timeout

    def expected(self, j: int, now: float, *, cut_off: bool = False) -> bool:
        """Whether j's message may still come: j is reachable, or (lockstep) j vanished less than
        ``vanished_wait`` ago without having finished the run (see "A neighbour that vanished")."""
        if self.reachable(j, now, cut_off=cut_off):
            return True
        s = self.nb[j]
        return (
            self.lockstep
            and s.gone_since is not None
            and not s.finished
            and now < s.gone_since + self._vanished_wait
        )

    def reachable(self, j: int, now: float, *, cut_off: bool = False) -> bool:
        """Whether j's message can still come: j is alive, or vanished less than the grace ago
        (its token's disappearance can overtake its last messages), or this session is cut off
        from its router (``hold_when_cut_off``), or was less than ``reconnect_grace`` ago."""
        if self._token_near(self.nb[j], now):
            return True
        if not self._hold:
            return False
        return cut_off or now < self._cut_off_at + self._reconnect_grace

    def _token_near(self, s: Neighbour, now: float) -> bool:
        """j's token is seen, or vanished less than the grace ago."""
        return s.alive or (s.gone_since is not None and now < s.gone_since + self._grace)

    # -- events: liveliness ----------------------------------------------------------------------

    def token_back(self, j: int, now: float) -> list[Ask]:
        """j's token is seen.  Back after being gone: j is out of step until it shows, and is
        asked where it is."""
        s = self.nb[j]
        asks: list[Ask] = []
        if not s.alive and s.seen:
            s.counters.back += 1
            s.finished = False
            s.in_step = False
            s.newest = None
            s.heard = now
            asks.append(self._ask(j, now))
        s.alive = s.seen = True
        s.gone_since = None
        return asks

    def token_gone(self, j: int, now: float, *, cut_off: bool = False) -> None:
        """j's token disappeared.  ``cut_off``: this session has no router now (read only with
        ``hold_when_cut_off``)."""
        s = self.nb[j]
        s.vanished_at = now
        if s.alive:
            s.gone_since = now
            s.counters.gone += 1
            if self._hold and cut_off:
                self._cut_off_at = now
        s.alive = False

    # -- events: messages and answers ------------------------------------------------------------

    def message(self, j: int, payload: bytes, now: float) -> None:
        """A payload on j's prediction key."""
        self._take(j, payload, now, answer=False)

    def message_decoded(self, j: int, step: int, values: NDArray[np.float64], now: float) -> None:
        """A payload on j's prediction key that the transport has already decoded and validated
        (as :func:`codec.decode_prediction` does, with a window of 2^62 around :attr:`step`):
        the same event as :meth:`message`, without decoding it again."""
        self._accept(self.nb[j], step, values, now, answer=False)

    def answer(self, j: int, payload: bytes, now: float) -> None:
        """One payload of j's answer to a query (kept: :meth:`start_at` takes it again)."""
        self.nb[j].last_answers.append(payload)
        self._take(j, payload, now, answer=True)

    def answer_complete(self, j: int, asked: float) -> None:
        """j's whole answer to the query asked at ``asked`` is in."""
        s = self.nb[j]
        s.answered_at = max(asked, s.answered_at)

    def _take(self, j: int, payload: bytes, now: float, *, answer: bool) -> None:
        s = self.nb[j]
        try:
            msg = codec.decode_prediction(
                payload, run=self._run_id, sender=j, step=self.step, window=2**62, n=self._n
            )
        except CodecError:
            s.counters.invalid += 1
            return
        self._accept(s, msg.step, msg.values, now, answer=answer)

    def _accept(
        self, s: Neighbour, step: int, values: NDArray[np.float64], now: float, *, answer: bool
    ) -> None:
        """A valid prediction of j for ``step``, on its key or (``answer``) from its answer."""
        if not answer:  # progress: an answer says where j is, not that j moves on
            s.heard = now
        elif s.in_step and step >= self.step + 2:
            # neighbours in step are at most one step apart (each needs the other's message to
            # move on): j, by its own account, has given up on us, so it is out of step
            s.leave_step()
        if s.newest is None or step > s.newest:
            s.newest = step
        if self._final_step is not None and step >= self._final_step:
            s.finished = True
        if abs(step - self.step) > self._window:
            # too far from this step to keep: from an in-step neighbour it cannot be one of its
            # messages (invalid); from one out of step it still tells where j is
            if s.in_step and not answer:
                s.counters.invalid += 1
            elif step < self.step and not answer:
                s.counters.late += 1
        elif step < self.step or step in s.pending:
            # an answer we asked for is no duplicate the network made, nor is the copy on the key
            # of a message we already took from an answer
            if not answer and not self._was_answered(s, step):
                s.counters.late += 1
        else:
            s.pending[step] = values
            if answer:
                s.recovered.add(step)

    @staticmethod
    def _was_answered(s: Neighbour, step: int) -> bool:
        """Whether j's step-``step`` message was already taken from an answer (then forget it)."""
        if step in s.recovered or step in s.from_answers:
            s.recovered.discard(step)
            if step in s.from_answers:
                s.from_answers.remove(step)
            return True
        return False

    def _ask(self, j: int, now: float) -> Ask:
        self.nb[j].asked = now
        return Ask(j, now)

    # -- events: the collect ---------------------------------------------------------------------

    def start_at(self, step: int) -> None:
        """The next collect is for ``step`` (a rejoining agent that does not start at 0): the
        answers kept are taken again for their step if it is near."""
        self.step = step
        for s in self.nb.values():
            for m in [m for m in s.pending if m < step]:
                del s.pending[m]
        for j, s in self.nb.items():
            for payload in s.last_answers:
                self._take(j, payload, s.heard, answer=True)  # an answer does not move `heard`

    def begin(self, step: int, now: float, deadline: float | None = None) -> None:
        """A collect for ``step`` starts (``deadline``: realtime, at most until then)."""
        self.step = step
        self.lockstep = deadline is None
        self._collects += 1
        self._start = now
        self._deadline = deadline
        self._waiting = tuple(self.nb)

    def tick(self, now: float, *, cut_off: bool = False) -> Decision:
        """Decide after the events so far: who is still waited for, what to ask, whether done.

        ``cut_off``: this session has no router now (read only with ``hold_when_cut_off``)."""
        step, asks = self.step, []
        for j in self._waiting:
            s = self.nb[j]
            if step in s.pending or s.in_step or s.newest is None:
                continue
            if step <= s.newest < step + ANSWER_DEPTH and s.past_in != self._collects:
                # first seen at or past this step in this collect: the wait for an answer that
                # may hold its message starts now (asked again every ask_every below: right
                # after a reconnection the first query can find no route to j's queryable yet)
                s.past_at, s.past_in = now, self._collects
                asks.append(self._ask(j, now))
        if self._hold and cut_off and any(not self._token_near(s, now) for s in self.nb.values()):
            self._cut_off_at = now  # the reconnect grace of a vanished neighbour counts from here
        waiting, gave_up, nb, until = [], [], self.nb, self._start + self.timeout
        for j in self._waiting:
            s = nb[j]
            if step in s.pending:
                continue
            # a live neighbour in step is waited for until the timeout (waits_for, first case)
            if (
                (now < until)
                if (s.in_step and s.alive)
                else self.waits_for(j, now, cut_off=cut_off)
            ):
                waiting.append(j)
            else:
                gave_up.append(j)
        self._waiting = tuple(waiting)
        done = not self._waiting or (self._deadline is not None and now >= self._deadline)
        if not done:
            for j in self._waiting:  # in-step neighbours are not asked: the ordinary path
                s = self.nb[j]
                if not s.in_step and now - max(self._start, s.asked) >= self._ask_every:
                    asks.append(self._ask(j, now))
        return Decision(self._waiting, tuple(gave_up), tuple(asks), done)

    def end(self) -> Inbox:
        """The collect ends: each neighbour's step-m message, counted received or lost."""
        step, inbox = self.step, {}
        for j, s in self.nb.items():
            values = s.pending.pop(step, None)
            c = s.counters
            if values is None:
                c.lost += 1
                if self.lockstep and not s.alive:
                    s.leave_step()  # lost because j is gone (a live but silent j stays)
            else:
                c.received += 1
                if step in s.recovered:  # from j's answer: says nothing about the route from j
                    c.recovered += 1
                    s.recovered.discard(step)
                    s.from_answers.append(step)  # its copy on the key is no duplicate
                elif s.newest is None or s.newest <= step:  # j is not known to be further
                    s.in_step = True
            inbox[j] = values
            if s.pending:  # most often empty here: nothing to forget
                for m in [m for m in s.pending if m < step]:
                    del s.pending[m]
            if s.recovered:
                s.recovered.intersection_update(s.pending)
        self.step = step + 1
        self._waiting = ()
        return inbox
