"""The plant's safety layer: which commands execute, which are rejected, and the wait."""

import asyncio
import math
import time

import pytest

from packline.deploy.safety import CommandGate, Reason, SpeedLimits, check_command, limit_accel

LIMITS = SpeedLimits(v_min=0.0, v_max=0.30, a_max=0.05, control_s=1.0)


@pytest.mark.parametrize(
    "step, speed, current, is_open, reason",
    [
        (5, 0.14, 5, True, None),
        (5, 0.0, 5, True, None),  # both ends of the range are valid
        (5, 0.30, 5, True, None),
        (4, 0.14, 5, True, Reason.LATE),
        (5, 0.14, 5, False, Reason.LATE),  # the step has executed
        (6, 0.14, 5, True, Reason.AHEAD),
        (5, math.nan, 5, True, Reason.NOT_FINITE),
        (5, math.inf, 5, True, Reason.NOT_FINITE),
        (5, -math.inf, 5, True, Reason.NOT_FINITE),
        (5, 0.3000001, 5, True, Reason.OUT_OF_RANGE),
        (5, -1e-9, 5, True, Reason.OUT_OF_RANGE),
    ],
)
def test_check_command(step, speed, current, is_open, reason):
    assert check_command(step, speed, current, is_open, LIMITS) is reason


def test_limit_accel_holds_the_change_per_step_to_a_max():
    assert limit_accel(0.20, 0.14, LIMITS) == pytest.approx(0.19)
    assert limit_accel(0.05, 0.14, LIMITS) == pytest.approx(0.09)
    assert limit_accel(0.16, 0.14, LIMITS) == 0.16


def test_gate_takes_the_first_valid_answer_and_rejects_the_rest():
    async def scenario():
        log = []
        gate = CommandGate(LIMITS, log.append)
        assert gate.offer(0, 0.1) is Reason.IDLE  # nothing open yet
        gate.open(3)
        wait = asyncio.ensure_future(gate.wait(1.0))
        assert gate.offer(4, 0.1) is Reason.AHEAD
        assert gate.offer(2, 0.1) is Reason.LATE
        assert gate.offer(3, 0.12) is None
        answer = await wait
        assert (answer.step, answer.speed, answer.shadow) == (3, 0.12, False)
        assert answer.round_trip_ms >= 0
        assert gate.offer(3, 0.12) is Reason.LATE  # a second answer to an executed step
        assert gate.rejected == {Reason.IDLE: 1, Reason.AHEAD: 1, Reason.LATE: 2}
        assert gate.rejected_total == 4 and len(log) == 4 and "ahead" in log[1]

    asyncio.run(scenario())


def test_an_invalid_answer_ends_the_wait_without_one_and_a_deadline_too():
    async def scenario():
        gate = CommandGate(LIMITS)
        gate.open(0)
        wait = asyncio.ensure_future(gate.wait(None))  # forever, unless answered
        assert gate.offer(0, math.nan) is Reason.NOT_FINITE
        assert await wait is None
        gate.open(1)
        wait = asyncio.ensure_future(gate.wait(5.0))
        assert gate.offer(1, 0.5) is Reason.OUT_OF_RANGE
        assert await wait is None
        gate.open(2)
        assert await gate.wait(0.05) is None  # nobody answered in time
        assert gate.offer(2, 0.1) is Reason.LATE  # the late command after the deadline
        gate.open(3)
        wait = asyncio.ensure_future(gate.wait(1.0))
        assert gate.offer(3, 0.1, shadow=True) is None
        assert (await wait).shadow
        assert gate.rejected_total == 3

    asyncio.run(scenario())


def test_an_answer_in_the_deadline_turn_is_either_executed_or_rejected_never_dropped():
    """The deadline's timer and a command due in the same event-loop turn (issue 37 item 1).

    The loop is blocked past both, so the deadline fires first and the command runs
    in the same turn, before the waiter resumes: it must be rejected as late (the
    wait closed), or else be the answer the wait returns.
    """

    async def scenario():
        loop = asyncio.get_running_loop()
        gate = CommandGate(LIMITS)
        outcomes = []
        for k in range(20):
            gate.open(k)
            wait = asyncio.ensure_future(gate.wait(0.001))
            await asyncio.sleep(0)  # the waiter arms its deadline
            offered = []
            loop.call_later(0.001 + k * 1e-5, lambda k=k, o=offered: o.append(gate.offer(k, 0.1)))
            time.sleep(0.005)  # both are due when the loop runs again
            answer = await wait
            await asyncio.sleep(0.002)
            (reason,) = offered
            outcomes.append((reason, answer))
        for reason, answer in outcomes:
            if reason is None:  # answered Good: it must be the one executed
                assert answer is not None and answer.speed == 0.1
            else:
                assert reason is Reason.LATE and answer is None
        assert gate.rejected_total == sum(r is not None for r, _ in outcomes)

    asyncio.run(scenario())
