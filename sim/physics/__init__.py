"""JSBSim-backed quadcopter physics of the SITL stand-in (rigid body, motors, wind, IMU).

Use (one vehicle, one physics step at a time; the flight controller is in `sim.flight`):

    mc = Multicopter(vehicle_cfg, physics_cfg, rng, spawn_ned=(2.0, 1.5, 0.0))
    fc = FlightController(vehicle_cfg, limits_cfg, flight_control_cfg, mc.dt_s)
    fc.position_setpoint((2.0, 1.5, -3.0), 0.0)      # or attitude_setpoint / land / idle
    for _ in range(n):
        mc.step(fc.update(mc.truth()))
    truth, imu = mc.truth(), mc.imu()

`sim.physics.quad.SimulatedQuad` bundles the two (`run(n)`), `sim.physics.bench` times them.
Frames: NED about home (floor z = 0, the vehicle resting on it at z ~ 0), body FRD,
quaternions [w, x, y, z] body->NED, SI units. Motor order PX4 quad X (see TruthState).
Faults: `PhysicsConfig.mass_scale` (heavier vehicle), wind/gusts, IMU noise/bias, trim bias,
battery sag; at run time `Multicopter.set_payload_kg` and `Multicopter.set_wind`.
"""

from sim.physics.config import FlightControlConfig, PhysicsConfig
from sim.physics.multicopter import Multicopter
from sim.physics.state import TRUTH_COLUMNS, ImuSample, TruthState, truth_row

__all__ = [
    "TRUTH_COLUMNS",
    "FlightControlConfig",
    "ImuSample",
    "Multicopter",
    "PhysicsConfig",
    "TruthState",
    "truth_row",
]
