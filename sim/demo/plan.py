"""The flight plan as a small state machine advanced on every tick of simulated time.

PX4: arm, take off to the start's height, wait for the position hold to settle at the start
(`FlightSpec.start_ned_m`), `mode offboard`, `engage`, servo to the goal (0, 0, -1), hold,
`mode land`, disarm; ArduPilot: GUIDED first, then GUIDED_NOGPS. Each command goes to the
companion through its control socket (sim/demo/plan_commands.py), as `ibvs` sends it.

In lockstep a command is sent while the stand-in waits for our acknowledgement of a tick,
after the companion has finished its own step at that tick (sim/demo/probe.py), so it lands
at a tick fixed by simulated time: the same seed gives the same flight.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np

from companion.dialect import Dialect
from sim.demo import plan_commands as cmd
from sim.demo.plan_commands import CompanionCall, PlanCommand
from sim.demo.probe import CompanionProbe
from sim.demo.spec import FlightFailed, FlightSpec
from sim.demo.telemetry import Telemetry

OFFBOARD_MODES = ("offboard", "guided_nogps")  # where the companion flies (PX4, ArduPilot)
# Wall time given to the companion to finish a tick before a command is sent in it, when its
# control socket cannot tell us (sim/demo/probe.py); the bound on asking it.
COMPANION_SETTLE_S = 0.05
STEPPED_WAIT_S = 5.0  # generous: a timeout costs the flight its determinism
# Where nothing can happen for a while (waiting for the position hold, servoing, landing),
# we acknowledge this far ahead and look again then: the stand-in need not wait for us on
# every tick. The plan's checks then run every LOOK_AHEAD_S of simulated time.
LOOK_AHEAD_S = 0.2
# Wall time we wait for a command's thread once the telemetry shows its effect.
CONFIRM_WAIT_S = 0.5  # below the companion's 1 s lockstep stall fallback
BOOT_LIMIT_S = 120.0  # the autopilot's position estimate by then


class PlanPeer(Protocol):
    """What the plan needs of the lockstep peer it runs in (sim/demo/orchestrator.py)."""

    lockstep: bool
    probe: CompanionProbe | None
    telemetry: Telemetry

    def say(self, text: str) -> None: ...

    def command_started(self, requests_before: int | None = None) -> None: ...

    def pilot_mode(self, name: str) -> None: ...

    def kill_companion(self) -> None: ...

    def kill_standin(self) -> None: ...


class Plan:
    """The flight plan as a small state machine advanced on every tick of simulated time."""

    def __init__(self, spec: FlightSpec, socket_path: Path, peer: PlanPeer) -> None:
        self.spec = spec
        self.socket_path = socket_path
        self.peer = peer
        self.phase = "boot"
        self.phase_t = 0.0
        self.call: CompanionCall | None = None
        self.commands: list[tuple[float, str, int]] = []  # (t, command, exit code)
        self.retries = 0
        self.times: dict[str, float] = {}
        self.wall_times: dict[str, float] = {}  # wall clock (monotonic) at the same points
        self.engaged_at: float | None = None
        self.last_started = 0.0
        self.e0 = 0.0
        self.inside_since: float | None = None
        self.pending_events = sorted(spec.events, key=lambda e: e.after_s)
        self.converged_online = False
        self.done = False
        self.outcome: str | None = None  # a non-fatal verdict ("did not settle ...")
        self.companion_killed = False

    # --- helpers
    def command_running(self) -> bool:
        return self.call is not None and self.call.is_alive()

    def _enter(self, phase: str, t: float) -> None:
        self.phase, self.phase_t, self.retries = phase, t, 0
        self.times.setdefault(phase, t)
        self.wall_times.setdefault(phase, time.monotonic())
        self.peer.say(f"t = {t:6.2f} s  {phase}")

    def _start(self, t: float, command: PlanCommand) -> None:
        before = None
        if self.peer.lockstep:
            # Let the companion finish its own work for this tick first, so that a request it
            # handles itself (engage) always lands at its next step, never at this one.
            probe = self.peer.probe
            if probe is None or not probe.wait_stepped(t, STEPPED_WAIT_S):
                time.sleep(COMPANION_SETTLE_S)
            before = probe.control_requests() if probe is not None else None
        self.call = CompanionCall(command, self.socket_path, t)
        self.call.start()
        self.peer.command_started(before)

    def _result(self, t: float) -> int | None:
        """Exit code of the running command once it finished (None while it runs)."""
        if self.call is None or self.call.is_alive():
            return None
        call, self.call = self.call, None
        outcome = call.outcome
        assert outcome is not None  # the thread always sets it
        self.commands.append((t, call.command.label, outcome.code))
        self.peer.say("    " + outcome.line.replace("\n", "\n    "))
        return outcome.code

    def _retry_or_fail(self, t: float, what: str, rc: int, tries: int, every_s: float) -> None:
        self.retries += 1
        if self.retries >= tries:
            raise FlightFailed(f"{what} failed (exit code {rc}) after {tries} tries")
        self.phase_t = t + every_s  # try again then

    def _step_cmd(self, t: float, command: PlanCommand, next_phase: str, what: str,
                  tries: int = 5, every_s: float = 1.0,
                  done: Callable[[], bool] | None = None) -> None:
        """Issue `command` once its time has come; on success enter `next_phase`.

        `done` tells from the telemetry whether the step took effect anyway: on a lossy link
        the command may be executed while its COMMAND_ACK is lost (and a repeat refused)."""
        if self.call is None and t >= self.phase_t:
            if self.retries and done is not None and done():
                self.peer.say(f"t = {t:6.2f} s  ({what}: done, as the telemetry shows)")
                self._enter(next_phase, t)
                return
            self._start(t, command)
            return
        started = self.call.t_sim if self.call is not None else t
        if self.call is not None and self.call.is_alive() and done is not None and done():
            # The telemetry already shows the effect (the HEARTBEAT of this tick): the call's
            # thread needs no further tick to return, so wait for it before acknowledging
            # this tick. The plan then moves on at a tick fixed by simulated time, not by the
            # wall clock, and lockstep flights repeat exactly.
            self.call.join(CONFIRM_WAIT_S)
        rc = self._result(t)
        if rc is None:
            return
        if rc == 0:
            self._enter(next_phase, t)
            self.last_started = started
        else:
            self._retry_or_fail(t, what, rc, tries, every_s)

    def quiet_ticks(self, t: float, tick_s: float, during_call: bool = True) -> int:
        """How many ticks after `t` the plan surely does nothing but watch (0: it may act at
        the next tick). Bounded by LOOK_AHEAD_S, and never past a time the plan acts at.

        While a command runs (`during_call`) the plan waits for its effect in the telemetry
        (HEARTBEAT at 1 Hz, the climb) and collects the call's result at the grid's
        points; a call that ends without the effect showing (a refusal) is then seen at a
        point set by the wall clock, like any failure."""
        if self.done or (self.call is not None and not during_call):
            return 0
        # The next point of a fixed grid in simulated time, not LOOK_AHEAD_S after `t`: a
        # phase entered when a call returned (a wall-clock moment) then still looks at
        # the same ticks in every run.
        horizon = (math.floor(t / LOOK_AHEAD_S + 1e-6) + 1) * LOOK_AHEAD_S
        if self.phase == "boot":
            horizon = min(horizon, 2.0)
        elif self.phase in ("climb", "landing"):
            pass
        elif self.phase == "observe":
            horizon = min(horizon, self.phase_t + self.spec.observe_after_event_s)
        elif self.call is not None:
            pass  # a command under way: look again at the grid's next point
        elif self.phase == "servo" and self.engaged_at is not None:
            spec = self.spec
            ends = [self.engaged_at + spec.max_servo_s]
            if self.pending_events:
                ends.append(self.engaged_at + self.pending_events[0].after_s)
            if spec.servo_s is not None:
                ends.append(self.engaged_at + spec.servo_s)
            if self.inside_since is not None:
                ends.append(self.inside_since + spec.hold_s)
            horizon = min(horizon, *ends)
        elif t < self.phase_t:  # a command step waiting to (re)try
            horizon = min(horizon, self.phase_t)
        else:
            return 0
        return max(0, math.ceil((horizon - t) / tick_s - 1e-6))

    # --- the plan
    def on_tick(self, t: float) -> None:
        o, spec = self.peer.telemetry, self.spec
        if self.phase == "boot":
            # a real autopilot first needs its position estimate (the stand-in has one)
            if t >= 2.0 and o.estimate_ready:
                self._enter("guided" if spec.dialect == Dialect.ARDUPILOT else "arm", t)
            elif t > BOOT_LIMIT_S:
                raise FlightFailed(f"the autopilot had no position estimate {BOOT_LIMIT_S:g} s "
                                   "after its start")
        elif self.phase == "guided":
            self._step_cmd(t, cmd.mode("guided"), "arm", "ibvs mode guided",
                           done=lambda: o.mode == "guided")
        elif self.phase == "arm":
            self._step_cmd(t, cmd.arm(), "takeoff", "ibvs arm", tries=spec.arm_tries,
                           done=lambda: o.armed)
        elif self.phase == "takeoff":
            self._step_cmd(t, cmd.takeoff(spec.takeoff_altitude_m()), "climb", "ibvs takeoff",
                           done=lambda: o.airborne())
        elif self.phase == "climb":
            if o.position is None:
                return
            err = float(np.linalg.norm(o.position - np.array(spec.start_ned_m)))
            # from the takeoff's start (a tick fixed by simulated time), not from this phase's
            # (the moment the takeoff command returned)
            since = t - self.times.get("takeoff", self.phase_t)
            if err < spec.start_tolerance_m and o.speed() < 0.05 and since > 3.0:
                self._enter("offboard", t)
            elif t - self.phase_t > 45.0:
                raise FlightFailed(f"the vehicle did not reach the start {spec.start_ned_m} "
                                   f"within 45 s of the takeoff (at "
                                   f"{np.round(o.position, 2).tolist()})")
        elif self.phase == "offboard":
            self._step_cmd(t, cmd.mode("offboard"), "engage", "ibvs mode offboard", tries=5,
                           done=lambda: o.mode in OFFBOARD_MODES)
        elif self.phase == "engage":
            self._step_cmd(t, cmd.engage(), "servo", "ibvs engage", tries=20, every_s=0.5)
            if self.phase == "servo":
                # the companion engages at its next step, the tick after the request
                self.engaged_at = self.last_started + 0.02
                self.e0 = o.goal_error_at(self.engaged_at)
        elif self.phase == "servo":
            self._servo(t)
        elif self.phase == "observe":
            if t - self.phase_t >= spec.observe_after_event_s:
                self._finish(t)
        elif self.phase == "land":
            self._step_cmd(t, cmd.mode("land"), "landing", "ibvs mode land", tries=5,
                           done=lambda: o.mode == "land")
        elif self.phase == "landing":
            if not o.armed:
                self._finish(t)
            elif o.landed and t - self.phase_t > 3.0 and self.call is None:
                self._start(t, cmd.disarm())
            elif self.call is not None:
                self._result(t)
            if t - self.phase_t > 40.0:
                raise FlightFailed("the vehicle did not land and disarm within 40 s")

    def _servo(self, t: float) -> None:
        peer, o, spec = self.peer, self.peer.telemetry, self.spec
        assert self.engaged_at is not None
        since = t - self.engaged_at
        while self.pending_events and since >= self.pending_events[0].after_s:
            ev = self.pending_events.pop(0)
            peer.say(f"t = {t:6.2f} s  event: {ev.action} {ev.arg}".rstrip())
            self.times.setdefault(f"event_{ev.action}", t)
            if ev.action == "pilot_mode":
                peer.pilot_mode(ev.arg)
            elif ev.action == "kill_standin":  # a crash of the stand-in: the flight fails
                peer.kill_standin()
            elif ev.action == "kill_companion":
                peer.kill_companion()
                self.companion_killed = True
                self._enter("observe", t)
                return
            else:
                raise FlightFailed(f"unknown plan event {ev.action!r}")
        # A scripted event may change the mode (a pilot's switch, a failsafe); before the
        # first one nothing may. Judged from HEARTBEATs that came after the engagement only:
        # on a lossy link the last one we got may be older than the switch to offboard.
        scripted_from = (self.engaged_at + min(e.after_s for e in spec.events)
                         if spec.events else math.inf)
        left = o.first_mode_since(self.engaged_at, exclude=OFFBOARD_MODES)
        if not spec.allow_mode_change and left is not None and left[0] < scripted_from:
            raise FlightFailed(f"the autopilot left offboard control (mode {left[1]}) at "
                               f"t = {left[0]:.2f} s")
        err = o.goal_error()
        if err <= 0.05 * self.e0:
            if self.inside_since is None:
                self.inside_since = t
        else:
            self.inside_since = None
        if spec.servo_s is not None:
            if since >= spec.servo_s:
                self._end_servo(t)
        elif self.inside_since is not None and t - self.inside_since >= spec.hold_s:
            self.converged_online = True
            self._end_servo(t)
        elif since >= spec.max_servo_s:
            self.outcome = f"not settled within {spec.max_servo_s:g} s of engagement"
            self._end_servo(t)

    def _end_servo(self, t: float) -> None:
        self.times["servo_end"] = t
        self.wall_times["servo_end"] = time.monotonic()
        if self.spec.land and not self.companion_killed:
            self._enter("land", t)
        else:
            self._finish(t)

    def _finish(self, t: float) -> None:
        self.times["done"] = t
        self.done = True
