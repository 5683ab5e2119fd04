"""The lockstep neighbour rules (dat_runtime.transport.neighbours), one deterministic test per rule
of the Zenoh transport's docstring, then a hypothesis state machine over random event orders.

No sessions, no sleeps: time is a number the test passes in.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
)

from dat_runtime.transport import codec
from dat_runtime.transport.neighbours import ANSWER_DEPTH, ANSWER_WAIT, Ask, Neighbours

RUN = codec.run_id("neighbours")
N = 3
# binary fractions, so sums of times are exact
TIMEOUT, GRACE, ASK_EVERY, VANISHED_WAIT = 10.0, 0.125, 0.25, 30.0


def value(j: int, m: int) -> np.ndarray:
    return np.arange(N, dtype=float) + 100.0 * j + m


def payload(j: int, m: int) -> bytes:
    return codec.encode_prediction(RUN, j, m, value(j, m))


def rules(neighbours=(1,), **kw) -> Neighbours:
    """Rules of an agent whose neighbours' tokens are all seen at time 0."""
    kw = {"timeout": TIMEOUT, "gone_grace": GRACE, "ask_every": ASK_EVERY, **kw}
    r = Neighbours(neighbours, run_id=RUN, n=N, now=0.0, **kw)
    for j in neighbours:
        assert r.token_back(j, 0.0) == []  # first seen: not "back"
    return r


def collect(r: Neighbours, step: int, times, deadline: float | None = None, **tick):
    """Begin at times[0], tick at each time until done; (inbox, the time it was done or None)."""
    r.begin(step, times[0], deadline)
    for t in times:
        if r.tick(t, **tick).done:
            return r.end(), t
    return r.end(), None


def go_out_of_step(r: Neighbours, j: int = 1, at: float = 1.0) -> None:
    """j's token goes and comes back (a restart, a healed link): j is out of step."""
    r.token_gone(j, at)
    asks = r.token_back(j, at + 0.0625)
    assert asks == [Ask(j, at + 0.0625)] and not r.nb[j].in_step


# -- in step -------------------------------------------------------------------------------------


def test_an_in_step_message_is_taken_and_not_waited_for_again() -> None:
    r = rules()
    r.begin(0, 0.0)
    assert r.tick(0.0).waiting == (1,)
    r.message(1, payload(1, 0), 0.5)
    d = r.tick(0.5)
    assert d.done and d.gave_up == () and d.asks == ()
    inbox = r.end()
    assert inbox[1].tobytes() == value(1, 0).tobytes()
    c = r.counters()[1]
    assert (c.received, c.lost, c.late) == (1, 0, 0) and r.nb[1].in_step


def test_a_live_silent_neighbour_is_waited_for_timeout_then_lost_and_stays_in_step() -> None:
    r = rules()
    r.begin(0, 5.0)
    assert r.tick(5.0 + TIMEOUT - 1e-6).waiting == (1,)
    d = r.tick(5.0 + TIMEOUT)
    assert d.done and d.gave_up == (1,)
    assert r.end() == {1: None}
    assert r.counters()[1].lost == 1 and r.nb[1].in_step


def test_in_step_neighbours_are_never_asked() -> None:
    r = rules()
    r.begin(0, 0.0)
    assert all(r.tick(t).asks == () for t in np.arange(0.0, TIMEOUT, ASK_EVERY / 2))


def test_a_message_for_a_later_step_is_kept_for_it_and_this_step_still_waited_for() -> None:
    r = rules()
    r.message(1, payload(1, 1), 0.125)  # out of order: step 1 before step 0
    inbox, done = collect(r, 0, [0.2, 0.3])
    assert done is None and inbox == {1: None}  # never done: step 0 was still waited for
    inbox, done = collect(r, 1, [4.0])
    assert done == 4.0 and inbox[1].tobytes() == value(1, 1).tobytes()


def test_a_message_for_a_closed_step_and_a_duplicate_are_late() -> None:
    r = rules()
    collect(r, 0, [0.0, TIMEOUT])  # step 0 lost
    r.message(1, payload(1, 0), 11.0)  # closed
    r.message(1, payload(1, 1), 11.0)
    r.message(1, payload(1, 1), 11.0)  # duplicate
    assert r.counters()[1].late == 2
    assert collect(r, 1, [11.0])[0][1] is not None


def test_invalid_payloads_and_steps_beyond_the_window_are_invalid() -> None:
    r = rules(window=8)
    r.message(1, b"junk", 0.0)
    r.message(1, codec.encode_prediction(RUN, 2, 0, value(2, 0)), 0.0)  # another sender's
    r.message(1, payload(1, 9), 0.0)  # in step, 9 steps ahead of step 0
    assert r.counters()[1].invalid == 3 and r.nb[1].pending == {}


# -- gone ----------------------------------------------------------------------------------------


def test_a_gone_neighbour_is_waited_for_during_the_grace_then_lost_and_out_of_step() -> None:
    r = rules()
    r.begin(0, 0.0)
    r.token_gone(1, 1.0)
    assert r.tick(1.0 + GRACE - 1e-6).waiting == (1,)  # its last message may still come
    d = r.tick(1.0 + GRACE)
    assert d.done and d.gave_up == (1,)
    assert r.end() == {1: None}
    c = r.counters()[1]
    assert (c.gone, c.lost) == (1, 1) and not r.nb[1].in_step


def test_a_message_overtaken_by_its_senders_token_removal_is_taken() -> None:
    r = rules()
    r.begin(0, 0.0)
    r.token_gone(1, 1.0)
    r.message(1, payload(1, 0), 1.05)
    assert r.tick(1.05).done
    assert r.end()[1] is not None


def test_the_grace_counts_once_per_disappearance() -> None:
    r = rules()
    r.token_gone(1, 1.0)
    assert collect(r, 0, [1.0 + GRACE])[1] == 1.0 + GRACE  # not waited past the grace
    assert collect(r, 1, [5.0])[1] == 5.0  # nor at a later step


def test_a_realtime_loss_of_a_gone_neighbour_does_not_put_it_out_of_step() -> None:
    r = rules()
    r.token_gone(1, 1.0)
    assert collect(r, 0, [1.0 + GRACE], deadline=1.5) == ({1: None}, 1.0 + GRACE)
    assert r.nb[1].in_step  # lockstep only


def test_the_realtime_deadline_ends_the_collect() -> None:
    r = rules()
    inbox, done = collect(r, 0, [0.0, 0.1, 0.2], deadline=0.2)
    assert (inbox, done) == ({1: None}, 0.2) and r.counters()[1].lost == 1


# -- a neighbour that vanished ---------------------------------------------------------------------


def test_a_vanished_neighbour_is_waited_for_vanished_wait_no_longer() -> None:
    r = rules(vanished_wait=VANISHED_WAIT, timeout=100.0, final_step=50)
    r.begin(0, 0.0)
    r.token_gone(1, 2.0)
    assert r.tick(2.0 + VANISHED_WAIT - 1e-6).waiting == (1,)
    assert r.tick(2.0 + VANISHED_WAIT).gave_up == (1,)


def test_a_vanished_neighbour_is_not_waited_for_under_the_realtime_clock() -> None:
    r = rules(vanished_wait=VANISHED_WAIT, final_step=50)
    r.token_gone(1, 1.0)
    assert collect(r, 0, [1.0 + GRACE], deadline=100.0)[1] == 1.0 + GRACE


def test_a_neighbour_that_finished_the_run_is_not_waited_for_when_it_vanishes() -> None:
    r = rules(vanished_wait=VANISHED_WAIT, final_step=1)
    for m in (0, 1):
        r.message(1, payload(1, m), 0.0)
        collect(r, m, [0.0])
    r.token_gone(1, 1.0)
    assert collect(r, 2, [1.0 + GRACE])[1] == 1.0 + GRACE


def test_a_vanished_neighbour_restarted_in_time_is_taken_back() -> None:
    r = rules(vanished_wait=VANISHED_WAIT, final_step=50)
    r.begin(0, 0.0)
    r.token_gone(1, 1.0)
    assert r.tick(5.0).waiting == (1,)
    assert r.token_back(1, 6.0) == [Ask(1, 6.0)]
    r.message(1, payload(1, 0), 7.0)
    assert r.tick(7.0).done
    assert r.end()[1] is not None
    c = r.counters()[1]
    assert (c.gone, c.back, c.received) == (1, 1, 1) and r.nb[1].in_step


# -- back, out of step -----------------------------------------------------------------------------


def test_a_neighbour_back_is_out_of_step_counted_asked_and_no_longer_finished() -> None:
    r = rules(final_step=0)
    r.message(1, payload(1, 0), 0.0)
    assert r.nb[1].finished
    r.token_gone(1, 1.0)
    assert r.token_back(1, 2.0) == [Ask(1, 2.0)]
    s = r.nb[1]
    assert (s.counters.back, s.in_step, s.finished, s.newest) == (1, False, False, None)
    assert s.heard == 2.0


def test_a_rejoining_agent_starts_with_every_neighbour_out_of_step() -> None:
    assert not rules((1, 2), rejoin=True).nb[2].in_step


def test_out_of_step_a_message_on_the_key_puts_it_back_in_step() -> None:
    r = rules()
    go_out_of_step(r)
    r.message(1, payload(1, 0), 2.0)
    assert collect(r, 0, [2.0])[0][1] is not None and r.nb[1].in_step


def test_out_of_step_a_message_from_an_answer_is_recovered_and_leaves_it_out_of_step() -> None:
    r = rules()
    go_out_of_step(r)
    r.answer(1, payload(1, 0), 2.0)
    inbox, _ = collect(r, 0, [2.0])
    assert inbox[1].tobytes() == value(1, 0).tobytes()
    c = r.counters()[1]
    assert (c.received, c.recovered) == (1, 1) and not r.nb[1].in_step
    r.message(1, payload(1, 0), 2.5)  # its copy on the key, after it came from the answer
    assert r.counters()[1].late == 0


def test_out_of_step_a_kept_message_with_a_later_step_heard_does_not_put_it_in_step() -> None:
    r = rules()
    go_out_of_step(r)
    r.message(1, payload(1, 0), 2.0)
    r.message(1, payload(1, 1), 2.0)
    collect(r, 0, [2.0])
    assert not r.nb[1].in_step
    collect(r, 1, [2.0])
    assert r.nb[1].in_step


def test_out_of_step_far_past_the_step_is_not_waited_for_nor_asked() -> None:
    r = rules()
    go_out_of_step(r)
    r.message(1, payload(1, ANSWER_DEPTH), 2.0)  # ANSWER_DEPTH steps past step 0
    r.begin(0, 2.0)
    d = r.tick(2.0)
    assert d.done and d.gave_up == (1,) and d.asks == ()


def test_out_of_step_just_past_the_step_waits_for_an_answer_asked_since() -> None:
    r = rules()
    go_out_of_step(r)
    r.begin(3, 2.0)
    assert r.tick(2.0).asks == ()  # behind (not heard since it came back): only waited for
    r.message(1, payload(1, 4), 50.0)  # long after the collect began: j is past step 3
    d = r.tick(50.0)
    assert d.waiting == (1,) and d.asks == (Ask(1, 50.0),)
    r.answer_complete(1, 49.0)  # an answer to an older query says nothing
    assert r.tick(50.0 + ANSWER_WAIT * ASK_EVERY - 1e-6).waiting == (1,)
    assert r.tick(50.0 + ANSWER_WAIT * ASK_EVERY).gave_up == (1,)  # from when j was seen past


def test_out_of_step_a_complete_answer_with_the_message_ends_the_wait() -> None:
    r = rules()
    go_out_of_step(r)
    r.message(1, payload(1, 4), 2.0)
    r.begin(3, 2.0)
    (ask,) = r.tick(2.0).asks
    r.answer(1, payload(1, 3), 2.125)
    r.answer_complete(1, ask.asked)
    assert r.tick(2.125).done
    assert r.end()[1].tobytes() == value(1, 3).tobytes() and r.counters()[1].recovered == 1


def test_out_of_step_a_complete_answer_without_the_message_gives_it_up() -> None:
    r = rules()
    go_out_of_step(r)
    r.message(1, payload(1, 4), 2.0)
    r.begin(3, 2.0)
    (ask,) = r.tick(2.0).asks
    r.answer(1, payload(1, 4), 2.125)  # j no longer has its step-3 message
    r.answer_complete(1, ask.asked)
    d = r.tick(2.125)
    assert d.done and d.gave_up == (1,)
    assert r.end() == {1: None} and r.counters()[1].lost == 1


def test_out_of_step_behind_is_waited_for_while_it_makes_progress() -> None:
    r = rules()
    go_out_of_step(r)  # back at 1.01
    r.begin(5, 2.0)
    r.message(1, payload(1, 1), 8.0)
    r.message(1, payload(1, 2), 16.0)
    assert r.tick(16.0 + TIMEOUT - 1e-6).waiting == (1,)  # each message restarts the timeout
    assert r.tick(16.0 + TIMEOUT).gave_up == (1,)


def test_out_of_step_not_heard_since_it_came_back_is_waited_for_timeout_from_then() -> None:
    r = rules()
    go_out_of_step(r, at=1.0)
    back = r.nb[1].heard
    r.begin(0, 3.0)
    assert r.tick(back + TIMEOUT - 1e-6).waiting == (1,)
    assert r.tick(back + TIMEOUT).gave_up == (1,)  # from when it came back, not from 3.0


def test_out_of_step_neighbours_are_asked_every_ask_every_while_waited_for() -> None:
    r = rules()
    go_out_of_step(r, at=1.0)
    r.begin(0, 2.0)
    assert r.tick(2.0 + ASK_EVERY - 1e-6).asks == ()
    assert r.tick(2.0 + ASK_EVERY).asks == (Ask(1, 2.0 + ASK_EVERY),)
    assert r.tick(2.0 + 1.5 * ASK_EVERY).asks == ()
    assert r.tick(2.0 + 2 * ASK_EVERY).asks == (Ask(1, 2.0 + 2 * ASK_EVERY),)


def test_an_in_step_answer_two_steps_ahead_puts_the_neighbour_out_of_step() -> None:
    r = rules()
    r.answer(1, payload(1, 1), 0.0)  # one ahead: in step
    assert r.nb[1].in_step
    r.answer(1, payload(1, 2), 0.0)  # two ahead: j gave up on us
    assert not r.nb[1].in_step


def test_start_at_takes_the_kept_answers_for_their_step() -> None:
    r = rules(rejoin=True, window=8)
    for m in (17, 18, 19, 20):
        r.answer(1, payload(1, m), 0.5)  # too far from step 0 to keep; it tells where j is
    assert r.nb[1].newest == 20 and r.nb[1].pending == {}
    r.start_at(18)
    assert sorted(r.nb[1].pending) == [18, 19, 20]
    assert collect(r, 18, [1.0])[0][1].tobytes() == value(1, 18).tobytes()


def test_the_answer_wait_counts_from_this_collect_when_no_time_passed_since_the_last() -> None:
    """j seen past the step in an earlier collect that began at the same instant as this one is
    still first seen past it in this one: its answer is waited for from this collect's tick."""
    r = rules((2,), rejoin=True)
    for m in (0, 1, 2):
        if m == 1:
            r.answer(2, payload(2, 2), 0.0)  # j is at step 2: seen past step 1 at time 0
        r.begin(m, 0.0)
        r.tick(0.0)
        r.end()
    r.begin(3, 0.0)
    r.tick(0.0)
    r.answer(2, payload(2, 4), 0.0)
    d = r.tick(5.0)
    assert d.waiting == (2,) and Ask(2, 5.0) in d.asks
    assert r.tick(5.0 + ANSWER_WAIT * ASK_EVERY - 1e-6).waiting == (2,)
    assert r.tick(5.0 + ANSWER_WAIT * ASK_EVERY).gave_up == (2,)


# -- cut off from the router (client sessions) -----------------------------------------------------


def test_cut_off_a_vanished_neighbour_is_held_for_as_live_and_silent() -> None:
    r = rules(hold_when_cut_off=True)
    r.begin(0, 0.0)
    r.token_gone(1, 1.0, cut_off=True)
    assert r.tick(5.0, cut_off=True).waiting == (1,)  # past the grace, still waited for
    assert r.tick(TIMEOUT, cut_off=True).gave_up == (1,)  # as a silent neighbour: the timeout
    assert r.end() == {1: None} and r.counters()[1].lost == 1


def test_cut_off_the_hold_lasts_the_reconnect_grace_after_the_router_is_back() -> None:
    r = rules(hold_when_cut_off=True, timeout=100.0, reconnect_grace=3.0)
    r.begin(0, 0.0)
    r.token_gone(1, 1.0, cut_off=True)
    assert r.tick(4.0, cut_off=True).waiting == (1,)
    assert r.tick(4.0 + 3.0 - 1e-6).waiting == (1,)  # the router is back; the token not yet
    assert r.tick(4.0 + 3.0).gave_up == (1,)


def test_cut_off_by_default_the_hold_after_the_router_is_back_is_the_timeout() -> None:
    """A neighbour whose own reconnection comes seconds after this agent's (each client retries
    with its own back-off) is still held for, as a live and silent one, until the timeout."""
    r = rules(hold_when_cut_off=True)
    r.begin(0, 0.0)
    r.token_gone(1, 1.0, cut_off=True)
    assert r.tick(2.0, cut_off=True).waiting == (1,)
    assert r.tick(2.0 + 5.0).waiting == (1,)  # the router back 5 s ago, the token not yet
    assert r.tick(TIMEOUT - 1e-6).waiting == (1,)
    assert r.tick(TIMEOUT).gave_up == (1,)


def test_without_the_hold_a_vanished_token_is_gone_even_when_cut_off() -> None:
    r = rules()
    r.begin(0, 0.0)
    r.token_gone(1, 1.0, cut_off=True)
    assert r.tick(1.0 + GRACE, cut_off=True).gave_up == (1,)


# -- random event orders ---------------------------------------------------------------------------


class NeighbourMachine(RuleBasedStateMachine):
    """Agent 0 with neighbours 1 and 2 (lockstep, vanished_wait), driven by random events.

    The model keeps, independently of the rules' own state, what was given to them and when; the
    invariants are the transport's promises:

    - a live neighbour is never waited for longer than ``timeout`` since the collect began or
      since it was last heard from (the timeout is longer than the answer wait);
    - each step's message of a neighbour is delivered exactly when it was given before its step
      ended, and counted once: received + lost = collects; a copy on the key of a message taken
      from an answer is never late;
    - an out-of-step neighbour heard ``ANSWER_DEPTH`` or more steps past the step is not waited
      for, and one just past it no longer than the answer wait from when it was seen past;
    - a vanished neighbour that did not finish is waited for while in step, up to
      ``vanished_wait`` after it vanished (bounded by the timeout), and no longer.
    """

    NB = (1, 2)
    FINAL = 12
    TIMEOUT, VANISHED_WAIT = 5.0, 2.0

    @initialize(rejoin=st.booleans())
    def start(self, rejoin: bool) -> None:
        self.r = Neighbours(
            self.NB,
            run_id=RUN,
            n=N,
            now=0.0,
            timeout=self.TIMEOUT,
            gone_grace=GRACE,
            ask_every=ASK_EVERY,
            rejoin=rejoin,
            final_step=self.FINAL,
            vanished_wait=self.VANISHED_WAIT,
        )
        self.now = 0.0
        self.collecting = False
        self.collects = 0
        self.alive = dict.fromkeys(self.NB, False)
        self.seen = dict.fromkeys(self.NB, False)
        self.gone_at: dict[int, float | None] = dict.fromkeys(self.NB, None)
        self.heard = dict.fromkeys(self.NB, 0.0)  # last key message or coming back
        self.given: dict[int, set[int]] = {j: set() for j in self.NB}  # steps given, kept
        self.from_answer: dict[int, set[int]] = {j: set() for j in self.NB}  # delivered so
        self.delivered: dict[int, set[int]] = {j: set() for j in self.NB}
        self.in_step = dict.fromkeys(self.NB, not rejoin)  # the docstring's rule, kept here
        self.newest: dict[int, int | None] = dict.fromkeys(self.NB, None)
        self.finished = dict.fromkeys(self.NB, False)
        self.past_seen: dict[int, float | None] = dict.fromkeys(self.NB, None)
        self.asked = dict.fromkeys(self.NB, -math.inf)  # the newest query sent to j
        self.answered = dict.fromkeys(self.NB, -math.inf)  # the newest query j answered in full
        self.waiting: tuple[int, ...] = ()
        for j in self.NB:
            self.token_back(j)

    # -- the neighbours' side

    def _heard_step(self, j: int, m: int) -> None:
        if self.newest[j] is None or m > self.newest[j]:
            self.newest[j] = m
        if m >= self.FINAL:
            self.finished[j] = True

    @rule(j=st.sampled_from(NB), ahead=st.integers(-2, ANSWER_DEPTH + 1))
    def message(self, j: int, ahead: int) -> None:
        m = max(0, self.r.step + ahead)
        late_before = self.r.counters()[j].late
        answered = m in self.from_answer[j]
        self.from_answer[j].discard(m)  # one copy on the key is expected, not two
        self.r.message(j, payload(j, m), self.now)
        self.heard[j] = self.now
        self._heard_step(j, m)
        if m >= self.r.step:
            self.given[j].add(m)
        if answered:  # its copy came from an answer: no duplicate
            assert self.r.counters()[j].late == late_before

    @rule(j=st.sampled_from(NB), ahead=st.integers(-1, ANSWER_DEPTH))
    def answer(self, j: int, ahead: int) -> None:
        m = max(0, self.r.step + ahead)
        late_before = self.r.counters()[j].late
        self.r.answer(j, payload(j, m), self.now)
        assert self.r.counters()[j].late == late_before  # an answer asked for is never late
        if self.in_step[j] and m >= self.r.step + 2:
            self._leave_step(j)
        self._heard_step(j, m)
        if m >= self.r.step:
            self.given[j].add(m)

    @rule(j=st.sampled_from(NB))
    def answer_complete(self, j: int) -> None:
        self.r.answer_complete(j, self.asked[j])
        self.answered[j] = max(self.answered[j], self.asked[j])

    @rule(j=st.sampled_from(NB))
    def token_gone(self, j: int) -> None:
        self.r.token_gone(j, self.now)
        if self.alive[j]:
            self.gone_at[j] = self.now
        self.alive[j] = False

    @rule(j=st.sampled_from(NB))
    def token_back(self, j: int) -> None:
        asks = self.r.token_back(j, self.now)
        back = not self.alive[j] and self.seen[j]
        assert asks == ([Ask(j, self.now)] if back else [])
        if back:
            self.asked[j] = self.now
        if back:
            self.in_step[j], self.newest[j], self.finished[j] = False, None, False
            self.heard[j] = self.now
        self.alive[j] = self.seen[j] = True
        self.gone_at[j] = None

    def _leave_step(self, j: int) -> None:
        if self.in_step[j]:
            self.in_step[j], self.newest[j] = False, None

    # -- this agent's side

    @precondition(lambda self: not self.collecting)
    @rule()
    def begin(self) -> None:
        self.r.begin(self.r.step, self.now)
        self.collecting, self.start = True, self.now
        self.waiting = self.NB
        self.past_seen = dict.fromkeys(self.NB, None)
        self.tick(0.0)

    @precondition(lambda self: self.collecting)
    @rule(dt=st.integers(0, 48).map(lambda k: k / 16))  # 0 to 3 s, exact sums
    def tick(self, dt: float) -> None:
        self.now += dt
        m, now = self.r.step, self.now
        d = self.r.tick(now)
        for ask in d.asks:
            assert ask.asked == now and ask.j in self.waiting and not self.in_step[ask.j]
            self.asked[ask.j] = now
        assert set(d.waiting) <= set(self.waiting)  # given up on is given up on for the step
        for j in self.waiting:  # when j was first known just past the step, out of step
            newest = self.newest[j]
            if (
                not self.in_step[j]
                and m not in self.given[j]
                and newest is not None
                and m <= newest < m + ANSWER_DEPTH
                and self.past_seen[j] is None
            ):
                self.past_seen[j] = now
        for j in d.waiting:
            assert m not in self.given[j]  # a message that is there is not waited for
            seen = self.past_seen[j]
            answer_wait = seen is not None and now < seen + ANSWER_WAIT * ASK_EVERY
            if self.alive[j]:
                assert now < max(self.start, self.heard[j]) + self.TIMEOUT or answer_wait
            else:  # vanished: no longer than vanished_wait (or the grace, or for an answer)
                assert now < self.gone_at[j] + max(GRACE, self.VANISHED_WAIT) or answer_wait
            if not self.in_step[j] and self.newest[j] is not None and self.newest[j] >= m:
                assert self.newest[j] < m + ANSWER_DEPTH  # known past: never waited for
                assert now < self.past_seen[j] + ANSWER_WAIT * ASK_EVERY
        for j in set(self.waiting) - set(d.waiting):
            if m in self.given[j]:
                continue
            # a vanished neighbour in step, not finished, is waited for up to vanished_wait
            gone = self.gone_at[j]
            if self.in_step[j] and not self.finished[j] and gone is not None:
                assert now >= min(gone + self.VANISHED_WAIT, self.start + self.TIMEOUT)
            if self.in_step[j] and self.alive[j]:
                assert now >= self.start + self.TIMEOUT  # a live one: the timeout
            seen, newest = self.past_seen[j], self.newest[j]
            if not self.in_step[j] and newest is not None and m <= newest < m + ANSWER_DEPTH:
                # just past the step: its answer, which may hold the message, is waited for
                assert seen is not None
                assert self.answered[j] >= seen or now >= seen + ANSWER_WAIT * ASK_EVERY
        self.waiting = d.waiting
        assert d.done == (not d.waiting)

    @precondition(lambda self: self.collecting)
    @rule()
    def silence(self) -> None:
        """Nothing happens for a whole timeout."""
        self.tick(self.TIMEOUT)

    @precondition(lambda self: self.collecting)
    @rule()
    def end(self) -> None:
        m = self.r.step
        recovered = {j: self.r.nb[j].recovered.copy() for j in self.NB}
        inbox = self.r.end()
        self.collecting = False
        self.collects += 1
        for j in self.NB:
            assert (inbox[j] is not None) == (m in self.given[j])
            if inbox[j] is None:
                if not self.alive[j]:
                    self._leave_step(j)
            else:
                assert inbox[j].tobytes() == value(j, m).tobytes()
                assert m not in self.delivered[j]
                self.delivered[j].add(m)
                if m in recovered[j]:
                    self.from_answer[j].add(m)
                elif self.newest[j] is None or self.newest[j] <= m:
                    self.in_step[j] = True
            self.given[j] = {s for s in self.given[j] if s > m}

    @invariant()
    def counted_once(self) -> None:
        for j, c in self.r.counters().items():
            assert c.received + c.lost == self.collects
            assert c.received == len(self.delivered[j])
            assert c.recovered <= c.received and c.invalid == 0

    @invariant()
    def model_agrees_on_step(self) -> None:
        for j in self.NB:
            assert self.r.nb[j].in_step == self.in_step[j]
            assert self.r.nb[j].alive == self.alive[j]


TestNeighbourMachine = NeighbourMachine.TestCase
TestNeighbourMachine.settings = settings(max_examples=300, stateful_step_count=40, deadline=None)
