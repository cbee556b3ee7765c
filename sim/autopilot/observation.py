"""What the autopilot last observed: simulated time, ground truth and IMU sample, with the
truth's numbers as plain floats worked out once per physics step."""

from __future__ import annotations

from sim.autopilot.geometry import euler_from_quat
from sim.autopilot.ports import Now, Truth
from sim.physics.state import TruthState


class Observation:
    """The latest time, truth and IMU sample the runner handed the autopilot."""

    def __init__(self) -> None:
        self.t_s = 0.0
        self.truth: Truth | None = None
        self.imu = None  # the last ImuSample (sim.physics), None before the first
        self._t_cached, self._t_us = 0.0, 0
        self._kin_cache: Kinematics | None = None

    @property
    def now(self) -> Now:
        return Now(self.t_s, self.truth)

    @property
    def time_boot_ms(self) -> int:
        return int(round(self.t_s * 1000.0))

    @property
    def time_usec(self) -> int:
        if self._t_cached != self.t_s:  # once per step, not once per message
            self._t_cached = self.t_s
            self._t_us = int(round(self.t_s * 1e6))
        return self._t_us

    def kinematics(self) -> Kinematics | None:
        """The truth's numbers as plain floats, worked out once per physics step: several
        messages a step read the same attitude, position and Euler angles."""
        truth = self.truth
        if truth is None:
            return None
        kin = self._kin_cache
        if kin is None or kin.truth is not truth:
            kin = Kinematics(truth)
            # only an immutable TruthState may be reused (a test's stand-in may change)
            self._kin_cache = kin if isinstance(truth, TruthState) else None
        return kin

    def motor_mean(self) -> float:
        kin = self.kinematics()
        if kin is None or not kin.motor:
            return 0.0
        return sum(kin.motor) / len(kin.motor)


class Kinematics:
    """One truth's position, velocity, attitude, rates and motor commands as Python floats
    (NED, body FRD, SI), with its Euler angles and geodetic position worked out on demand."""

    __slots__ = ("truth", "pos", "vel", "quat", "rates", "motor", "_euler", "geodetic")

    def __init__(self, truth: Truth) -> None:
        self.truth = truth
        if isinstance(truth, TruthState):  # one flat tuple, no arrays
            floats = truth.floats
            self.pos, self.vel = floats[0:3], floats[3:6]
            self.quat, self.rates = floats[6:10], floats[10:13]
            self.motor: tuple[float, ...] = floats[23:27]
        else:
            self.pos = tuple(float(v) for v in truth.position_ned)
            self.vel = tuple(float(v) for v in truth.velocity_ned)
            self.quat = tuple(float(v) for v in truth.quat_wxyz)
            self.rates = tuple(float(v) for v in truth.rates_body)
            cmd = truth.motor_command
            self.motor = () if cmd is None else tuple(float(v) for v in cmd)
        self._euler: tuple[float, float, float] | None = None
        self.geodetic: tuple[int, int, int] | None = None

    def euler(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) rad, computed once."""
        if self._euler is None:
            self._euler = euler_from_quat(self.quat)
        return self._euler
