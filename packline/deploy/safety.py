"""The machine's safety layer: which speed command the plant executes at each step.

A command is executed only if it answers the step the plant waits on, is finite and
lies in [v_min, v_max]; any other is rejected with its reason and counted, and never
reaches the line. A step with no valid command in time is commanded by the
machine's own controller (the fallback), whose command executes at k + gamma + delta
like the policy's, so nothing already in flight changes. a_B,max is a reported
measure, not a clamp, unless the plant limits it (:func:`limit_accel`).

Nothing here imports JAX or asyncua: :class:`CommandGate` is the plant's waiting
room between publishing step k and executing its command, fed by the OPC UA method
handler and awaited by the plant's clock.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import enum
import math
import time
from collections.abc import Callable


class Reason(enum.Enum):
    """Why a command was rejected (the value is what the plant logs)."""

    LATE = "late"  # answers a step the plant has already executed
    AHEAD = "ahead"  # answers a step the plant has not published yet
    NOT_FINITE = "not_finite"  # NaN or infinite speed
    OUT_OF_RANGE = "out_of_range"  # speed outside [v_min, v_max]
    TYPE = "type"  # arguments not (Int64, Double)
    IDLE = "idle"  # no step is open (the plant is not running a trace)


class Source(enum.Enum):
    """Who commanded a step (``Status/InCommand``)."""

    POLICY = "policy"  # the policy's valid command
    FALLBACK = "fallback"  # no valid command in time: the machine's own controller
    SHADOW = "shadow"  # the policy ran in shadow: the machine's controller commanded


@dataclasses.dataclass(frozen=True)
class SpeedLimits:
    """What a command must respect, and the accel limit the plant may apply.

    Attributes:
        v_min: lowest box belt speed, m/s.
        v_max: highest box belt speed, m/s.
        a_max: the smooth-control requirement a_B,max, m/s^2.
        control_s: the control step dk, s.
    """

    v_min: float
    v_max: float
    a_max: float
    control_s: float


def check_command(step: int, speed: float, current: int, open_: bool, limits: SpeedLimits):
    """Why a command ``(step, speed)`` may not execute now, or None when it may.

    Args:
        step: the control step the command says it answers.
        speed: the commanded box belt speed, m/s.
        current: the step the plant published last.
        open_: whether the plant still waits on ``current`` (False once it executed).
        limits: the speed range.

    Returns:
        A :class:`Reason`, or None for a valid command.
    """
    if step < current or (step == current and not open_):
        return Reason.LATE
    if step > current:
        return Reason.AHEAD
    if not math.isfinite(speed):
        return Reason.NOT_FINITE
    if not limits.v_min <= speed <= limits.v_max:
        return Reason.OUT_OF_RANGE
    return None


def limit_accel(speed: float, previous: float, limits: SpeedLimits) -> float:
    """``speed`` held within a_B,max of the previous command (``--limit-accel``).

    Consecutive commands at most ``a_max * control_s`` apart keep the executed speed's
    change per control step within a_B,max (the drive ramps faster than that).
    """
    step = limits.a_max * limits.control_s
    return min(max(speed, previous - step), previous + step)


@dataclasses.dataclass(frozen=True)
class Answer:
    """A valid answer to the open step.

    Attributes:
        step: the step it answers.
        speed: the commanded speed, m/s.
        shadow: a shadow report (what the policy would command), not a command.
        round_trip_ms: wall time from opening the step to this answer.
        by: the session that sent it (user and client application URI), or "".
    """

    step: int
    speed: float
    shadow: bool
    round_trip_ms: float
    by: str = ""


class CommandGate:
    """The step the plant waits on, and the commands offered for it.

    The plant calls :meth:`open` when it publishes step k and awaits :meth:`wait`;
    the OPC UA method handlers call :meth:`offer`. The first valid answer to the
    open step ends the wait; an invalid one for the open step (not finite, out of
    range) ends it without an answer (the step falls back); commands for other
    steps are rejected and the wait goes on. Every rejection is counted by reason.
    Single event loop: not thread-safe.
    """

    def __init__(self, limits: SpeedLimits, log: Callable[[str], None] | None = None):
        self.limits = limits
        self.step = -1
        self.is_open = False
        self.rejected: collections.Counter = collections.Counter()
        self._log = log or (lambda msg: None)
        self._opened_at = 0.0
        self._done: asyncio.Future | None = None
        self.shadow_report: Answer | None = None  # kept while a controller holds control

    @property
    def rejected_total(self) -> int:
        """Commands and shadow reports rejected so far, for any reason."""
        return sum(self.rejected.values())

    def open(self, step: int) -> None:
        """Start waiting on ``step`` (the plant has just published it)."""
        self.step = step
        self.is_open = True
        self.shadow_report = None
        self._opened_at = time.perf_counter()
        self._done = asyncio.get_running_loop().create_future()

    def close(self) -> None:
        """Stop taking answers for the current step (it executes now)."""
        self.is_open = False
        if self._done is not None and not self._done.done():
            self._done.set_result(None)

    def idle(self) -> None:
        """No trace is running: every command is rejected as :attr:`Reason.IDLE`."""
        self.close()
        self.step = -1

    def reject(self, reason: Reason, detail: str) -> Reason:
        """Count and log a rejection; returns ``reason``."""
        self.rejected[reason] += 1
        self._log(f"rejected ({reason.value}): {detail}")
        return reason

    def offer(
        self, step: int, speed: float, shadow: bool = False, by: str = "", ends: bool = True
    ) -> Reason | None:
        """A command (or shadow report) for ``step``: None if taken, else why not.

        A valid one answers the open step and ends the wait; a non-finite or
        out-of-range one for the open step ends the wait with no answer. A shadow
        report with ``ends`` False (a controller holds control) is checked and kept
        as :attr:`shadow_report` but leaves the wait to the command.
        """
        what = "shadow report" if shadow else "command"
        detail = f"{what} step={step} speed={speed!r} (plant at step {self.step}) by {by!r}"
        if self.step < 0:
            return self.reject(Reason.IDLE, detail)
        reason = check_command(step, speed, self.step, self.is_open, self.limits)
        if reason is not None:
            self.reject(reason, detail)
            if reason in (Reason.NOT_FINITE, Reason.OUT_OF_RANGE) and (ends or not shadow):
                self.close()
            return reason
        ms = 1000.0 * (time.perf_counter() - self._opened_at)
        answer = Answer(step, float(speed), shadow, ms, by)
        if shadow and not ends:
            self.shadow_report = answer
            return None
        self.is_open = False
        self._done.set_result(answer)
        return None

    async def wait(self, timeout: float | None) -> Answer | None:
        """The valid answer to the open step, or None at the deadline or on an invalid one.

        The deadline closes the gate itself: a timer callback, in one event-loop turn,
        stops taking answers and settles the wait with None. So an answer is either
        taken before that turn (and is the one returned, hence executed) or rejected
        as late after it; none is taken and then dropped while the waiter resumes.

        Args:
            timeout: seconds to wait; None waits forever.
        """
        done = self._done
        if done is None:
            return None
        expire = None
        if timeout is not None:
            expire = asyncio.get_running_loop().call_later(max(timeout, 0.0), self.close)
        try:
            return await asyncio.shield(done)  # a cancelled plant leaves the future alone
        finally:
            if expire is not None:
                expire.cancel()
            self.is_open = False


class ControlLease:
    """Who may command: one session at a time, until it releases or lapses.

    A session takes control with :meth:`request` (granted when nobody holds it, or
    when it holds it already: a renewal) and gives it back with :meth:`release`.
    Each executed step the holder did not command counts as missed
    (:meth:`step_done`), unless it renewed the lease meanwhile (:meth:`request`
    again: the plant renews it with each of the holder's commands, even a late
    one); after ``lapse_steps`` missed steps in a row the lease
    lapses and another session may take control. Sessions are compared by identity.

    Args:
        lapse_steps: missed steps in a row after which the lease lapses (>= 1).
    """

    def __init__(self, lapse_steps: int = 3):
        if lapse_steps < 1:
            raise ValueError(f"lapse_steps must be >= 1, got {lapse_steps}")
        self.lapse_steps = lapse_steps
        self.holder: object | None = None
        self.missed = 0
        self.lapses = 0

    def holds(self, who: object) -> bool:
        """Whether ``who`` holds control now."""
        return self.holder is not None and self.holder is who

    def request(self, who: object) -> bool:
        """Take or renew control; False while another session holds it."""
        if self.holder is not None and self.holder is not who:
            return False
        self.holder, self.missed = who, 0
        return True

    def release(self, who: object) -> bool:
        """Give control back; False when ``who`` does not hold it."""
        if not self.holds(who):
            return False
        self.holder, self.missed = None, 0
        return True

    def step_done(self, commanded_by_holder: bool) -> object | None:
        """Count one executed step; the session whose lease lapsed now, else None."""
        if self.holder is None:
            return None
        if commanded_by_holder:
            self.missed = 0
            return None
        self.missed += 1
        if self.missed < self.lapse_steps:
            return None
        lapsed, self.holder, self.missed = self.holder, None, 0
        self.lapses += 1
        return lapsed
