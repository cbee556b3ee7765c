"""The stand-in's quadcopter: JSBSim integrates the rigid body, this module makes the forces.

Why external forces and not the bundled F450 or JSBSim propulsion: the F450 is a 1.4 kg
airframe with its own flight control system and sensor files the package does not ship, and
JSBSim's electric-motor/propeller models do not expose the quantities the stand-in must own
(a first-order motor lag with a given time constant, a thrust curve normalised to the
autopilot's hover thrust, rotor drag linear in airspeed, a trim bias). So the project ships a
bare rigid body (`aircraft/ibvs_quad`, mass/inertia/gear rewritten from the config) and,
every step, this module computes the four rotor thrusts, the rotor torques, rotor drag and
the trim bias and hands JSBSim the net body force and moment as `external_reactions`
properties. JSBSim then integrates the 6-DOF motion (on its rotating WGS84 Earth, with its
gravity) and the spring-damper ground contact, one `run()` per fixed physics step.

Thrust model (docs/WIRE.md §2.8): motor i makes `F_max_i * c(u_i)` after a first-order lag,
c(u) = f u^2 + (1 - f) u, where the nominal F_max follows from the configured mass and hover
thrust (4 F_max c(T_h) = m g). The true F_max is scaled by `max_thrust_scale` (and a seeded
per-run spread), and `mass_scale` changes only the true mass, so the true hover thrust
differs from the configured one as on a real vehicle.
"""

from __future__ import annotations

import math
import os
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from companion.config import VehicleConfig
from sim.physics.config import PhysicsConfig
from sim.physics.imu import ImuModel
from sim.physics.motor_curve import command_for_relative_thrust, relative_thrust
from sim.physics.state import ImuSample, TruthState
from sim.rotations import quat_from_euler

# JSBSim prints a banner and model notes on stdout unless told otherwise.
os.environ.setdefault("JSBSIM_DEBUG", "0")
import jsbsim  # noqa: E402

FT = 0.3048  # m per ft
LBF = 4.4482216152605  # N per lbf
LBF_FT = LBF * FT  # N m per lbf ft
SLUG = 14.59390294  # kg per slug
G_NOMINAL = 9.80665
AIRCRAFT_DIR = Path(__file__).resolve().parent / "aircraft"
MODEL_NAME = "ibvs_quad"

# WGS84 and Earth rotation (for the NED frame about home and the effective gravity).
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
EARTH_RATE = 7.292115e-5

# Quad X geometry in body FRD (unit arm direction) and rotor spin (+1 = CCW seen from above,
# whose reaction torque yaws the body clockwise, i.e. positive about body z down).
MOTOR_DIRECTIONS = (
    (1.0, 1.0, +1.0),  # 1 front-right, CCW
    (-1.0, -1.0, +1.0),  # 2 rear-left, CCW
    (1.0, -1.0, -1.0),  # 3 front-left, CW
    (-1.0, 1.0, -1.0),  # 4 rear-right, CW
)


def geodetic_to_ecef(lat_rad: float, lon_rad: float, alt_m: float) -> np.ndarray:
    s, c = math.sin(lat_rad), math.cos(lat_rad)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)
    return np.array(
        [
            (n + alt_m) * c * math.cos(lon_rad),
            (n + alt_m) * c * math.sin(lon_rad),
            (n * (1.0 - WGS84_E2) + alt_m) * s,
        ]
    )


def ecef_to_ned_matrix(lat_rad: float, lon_rad: float) -> np.ndarray:
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    so, co = math.sin(lon_rad), math.cos(lon_rad)
    return np.array(
        [
            [-sl * co, -sl * so, cl],
            [-so, co, 0.0],
            [-cl * co, -cl * so, -sl],
        ]
    )


def effective_gravity(lat_rad: float, alt_m: float) -> float:
    """Down component of gravity plus centrifugal acceleration at a place (WGS84 + J2).

    Matches what JSBSim applies (checked against its at-rest gear force in the tests).
    """
    # Somigliana normal gravity with the free-air correction: already includes rotation.
    s2 = math.sin(lat_rad) ** 2
    g0 = 9.7803253359 * (1 + 0.00193185265241 * s2) / math.sqrt(1 - WGS84_E2 * s2)
    return g0 - 3.086e-6 * alt_m



def _write_aircraft(root: Path, vehicle: VehicleConfig, physics: PhysicsConfig, mass_kg: float,
                    inertia: tuple[float, float, float]) -> None:
    """Copy the project's aircraft with mass, inertia and gear taken from the config."""
    tree = ET.parse(AIRCRAFT_DIR / MODEL_NAME / f"{MODEL_NAME}.xml")
    mb = tree.getroot().find("mass_balance")
    assert mb is not None
    for tag, value in zip(("ixx", "iyy", "izz"), inertia, strict=True):
        mb.find(tag).text = f"{value:.9g}"  # type: ignore[union-attr]
    mb.find("emptywt").text = f"{mass_kg:.9g}"  # type: ignore[union-attr]
    d = vehicle.arm_length_m / math.sqrt(2.0)
    for contact in tree.getroot().iter("contact"):
        loc = contact.find("location")
        assert loc is not None
        # Structural frame: x aft, y right. Keep each leg's quadrant, put it under its motor.
        for axis in ("x", "y"):
            el = loc.find(axis)
            el.text = f"{math.copysign(d, float(el.text)):.6g}"  # type: ignore[union-attr,arg-type]
        contact.find("spring_coeff").text = f"{physics.gear_spring_n_m:.6g}"  # type: ignore[union-attr]
        contact.find("damping_coeff").text = f"{physics.gear_damping_n_s_m:.6g}"  # type: ignore[union-attr]
    out = root / "aircraft" / MODEL_NAME
    out.mkdir(parents=True)
    tree.write(out / f"{MODEL_NAME}.xml")


class Multicopter:
    """A 1 kg-class quad X in JSBSim with motors, rotor drag, trim bias, wind and an IMU.

    `step(u)` advances one fixed physics step (`dt_s`) with motor commands u (4,) in [0, 1]
    (PX4 motor order, see TruthState). `truth()` and `imu()` read the state after the step.
    All randomness comes from `rng` (child generators are split off at construction, so the
    wind, the IMU and the run-to-run spread do not disturb each other's streams).
    """

    def __init__(
        self,
        vehicle: VehicleConfig,
        physics: PhysicsConfig,
        rng: np.random.Generator,
        spawn_ned: tuple[float, float, float] = (2.0, 1.5, 0.0),
        spawn_yaw_rad: float = 0.0,
    ) -> None:
        spawn = np.asarray(spawn_ned, dtype=float)
        if spawn.shape != (3,) or not np.all(np.isfinite(spawn)):
            raise ValueError(f"spawn_ned must be three finite numbers, got {spawn_ned!r}")
        if spawn[2] > 0:
            raise ValueError(f"spawn_ned z must be on or above the floor (z <= 0), got {spawn[2]}")
        if not math.isfinite(spawn_yaw_rad):
            raise ValueError(f"spawn_yaw_rad must be finite, got {spawn_yaw_rad!r}")
        self.vehicle = vehicle
        self.physics = physics
        self.dt_s = 1.0 / physics.physics_hz
        self._world_rng = np.random.default_rng(int(rng.integers(2**63)))
        self._imu_rng = np.random.default_rng(int(rng.integers(2**63)))
        run_rng = np.random.default_rng(int(rng.integers(2**63)))

        # --- true vehicle
        self.mass_kg = vehicle.mass_kg * physics.mass_scale
        self._base_mass_kg = self.mass_kg
        # The extra mass sits at the CG (a bigger battery, a payload): inertia unchanged.
        inertia = tuple(float(i) for i in vehicle.inertia_kg_m2)
        self.inertia_kg_m2 = np.array(inertia)
        # The gear springs must be resolved by the fixed step (JSBSim's multistep integrators
        # go unstable past omega dt ~ 0.7 for an undamped oscillator).
        omega_dt = math.sqrt(4.0 * physics.gear_spring_n_m / self.mass_kg) * self.dt_s
        if omega_dt > 0.6:
            raise ValueError(
                f"physics.gear_spring_n_m = {physics.gear_spring_n_m:g} is too stiff for a "
                f"{self.mass_kg:g} kg vehicle at physics_hz = {physics.physics_hz:g}: lower it "
                f"or raise physics_hz (need 2 sqrt(k/m) / physics_hz <= 0.6)")
        lat0 = math.radians(physics.home_lat_deg)
        lon0 = math.radians(physics.home_lon_deg)
        self.gravity_m_s2 = effective_gravity(lat0, physics.home_alt_m)  # refined below
        f_true = physics.thrust_curve_factor
        nominal_total_max = vehicle.total_max_thrust_n(G_NOMINAL)
        scale = physics.max_thrust_scale
        if vehicle.max_thrust_per_motor_n is None or physics.hover_thrust is not None:
            # F_max = m g / c(T_h) (docs/WIRE.md §2.8) with the motors' own curve, so the
            # configured hover thrust is right up to max_thrust_scale and the run spread
            # (a true hover thrust of its own is right up to the spread alone).
            hover, scale = ((vehicle.hover_thrust, scale) if physics.hover_thrust is None
                            else (physics.hover_thrust, 1.0))
            nominal_total_max = vehicle.mass_kg * G_NOMINAL / relative_thrust(hover, f_true)
        spread = 1.0 + physics.max_thrust_run_std * float(run_rng.standard_normal())
        self._fmax0 = nominal_total_max / 4.0 * scale * spread
        self._sag_per_s = physics.max_thrust_sag_per_min / 60.0
        motor_tc_ms = (vehicle.motor_time_constant_ms if physics.motor_time_constant_ms is None
                       else physics.motor_time_constant_ms)
        self._alpha = 1.0 - math.exp(-self.dt_s / (motor_tc_ms * 1e-3))
        ctc_ms = physics.collective_time_constant_ms
        self._beta = 1.0 if not ctc_ms else 1.0 - math.exp(-self.dt_s / (ctc_ms * 1e-3))
        self._collective = 0.0  # the collective (mean relative thrust) through its own lag
        self._k_yaw = physics.yaw_moment_per_thrust_m
        self._arm_xy = vehicle.arm_length_m / math.sqrt(2.0)
        # per motor: (x d, y d, spin k), the factors of its thrust in the body moments
        self._arm_terms = tuple((sx * self._arm_xy, sy * self._arm_xy, spin * self._k_yaw)
                                for sx, sy, spin in MOTOR_DIRECTIONS)
        drag = vehicle.rotor_drag_per_s if physics.rotor_drag_per_s is None \
            else physics.rotor_drag_per_s
        # Drag coefficients per newton of thrust: at hover thrust (m g) they give
        # a = -drag * v_air.
        self._drag_xy = drag / self.gravity_m_s2
        drag_z = 0.05 if physics.vertical_drag_per_s is None else physics.vertical_drag_per_s
        self._drag_z = drag_z / self.gravity_m_s2
        bx, by = (b / self.gravity_m_s2 for b in physics.trim_bias_m_s2)
        norm = math.sqrt(1.0 + bx * bx + by * by)
        self._thrust_dir = (bx / norm, by / norm, -1.0 / norm)

        # --- JSBSim
        with tempfile.TemporaryDirectory(prefix="ibvs_jsbsim_") as tmp:
            _write_aircraft(Path(tmp), vehicle, physics, self.mass_kg, inertia)  # type: ignore[arg-type]
            fdm = jsbsim.FGFDMExec(tmp, None)
            fdm.set_debug_level(0)
            fdm.set_aircraft_path("aircraft")
            if not fdm.load_model(MODEL_NAME):
                raise RuntimeError("JSBSim could not load the stand-in aircraft model")
        fdm.set_dt(self.dt_s)
        self._fdm = fdm
        self._ecef_home = tuple(geodetic_to_ecef(lat0, lon0, physics.home_alt_m).tolist())
        self._ecef_to_ned = tuple(ecef_to_ned_matrix(lat0, lon0).reshape(-1).tolist())
        # Spawn: a local offset from home, converted with the local radii.
        s = math.sin(lat0)
        r_n = WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * s * s) ** 1.5
        r_e = WGS84_A / math.sqrt(1 - WGS84_E2 * s * s)
        static_sink = self.mass_kg * self.gravity_m_s2 / (4.0 * physics.gear_spring_n_m)
        height = -spawn[2] if spawn[2] < 0 else -static_sink
        fdm["ic/lat-geod-rad"] = lat0 + spawn[0] / (r_n + physics.home_alt_m)
        fdm["ic/long-gc-rad"] = lon0 + spawn[1] / ((r_e + physics.home_alt_m) * math.cos(lat0))
        fdm["ic/terrain-elevation-ft"] = physics.home_alt_m / FT
        fdm["ic/h-agl-ft"] = height / FT
        fdm["ic/psi-true-rad"] = spawn_yaw_rad % (2 * math.pi)
        fdm["ic/theta-rad"] = 0.0
        fdm["ic/phi-rad"] = 0.0
        for key in ("ic/u-fps", "ic/v-fps", "ic/w-fps", "ic/p-rad_sec", "ic/q-rad_sec",
                    "ic/r-rad_sec"):
            fdm[key] = 0.0
        if not fdm.run_ic():
            raise RuntimeError("JSBSim rejected the initial conditions")
        # The gravity JSBSim applies here (its J2 field minus the centrifugal part of the
        # Earth's rotation along the local vertical), for the hover thrust and accel_ned.
        rho = math.hypot(fdm["position/ecef-x-ft"], fdm["position/ecef-y-ft"]) * FT
        self.gravity_m_s2 = fdm["accelerations/gravity-ft_sec2"] * FT - \
            EARTH_RATE**2 * rho * math.cos(lat0)

        pm = fdm.get_property_manager()

        def node(name: str):
            n = pm.get_node(name, False)
            if n is None:
                raise RuntimeError(f"JSBSim property {name} is missing")
            return n

        self._set_payload = node("inertia/pointmass-weight-lbs[0]").set_double_value
        self._set_force = [node(f"external_reactions/body_f{a}/magnitude").set_double_value
                           for a in "xyz"]
        self._set_moment = [node(f"external_reactions/body_m{a}/magnitude-lbsft").set_double_value
                            for a in "xyz"]
        self._get = [node(n).get_double_value for n in (
            "position/ecef-x-ft", "position/ecef-y-ft", "position/ecef-z-ft",
            "velocities/v-north-fps", "velocities/v-east-fps", "velocities/v-down-fps",
            "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
            "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec",
            "forces/fbx-total-lbs", "forces/fby-total-lbs", "forces/fbz-total-lbs",
            "forces/fbz-gear-lbs",
        )]

        # --- state
        self._t = 0.0
        self._steps = 0
        self._thrust = [0.0, 0.0, 0.0, 0.0]
        self._command = [0.0, 0.0, 0.0, 0.0]
        self._wind_steady = tuple(float(w) for w in physics.wind_ned_m_s)
        self._gust = [0.0, 0.0, 0.0]
        self._gust_a = math.exp(-self.dt_s / physics.gust_time_constant_s)
        self._gust_b = physics.gust_std_m_s * math.sqrt(1.0 - self._gust_a**2)
        self._gust_noise = np.zeros((0, 3))
        self._gust_i = 0
        self._imu = ImuModel(physics, self._imu_rng)
        self._read_state()

    # ---------------------------------------------------------------- stepping

    def step(self, motor_commands: np.ndarray | list[float] | tuple[float, ...]) -> None:
        """Advance one physics step with motor commands (4,) in [0, 1] (clipped; NaN -> 0)."""
        if len(motor_commands) != 4:
            raise ValueError(f"motor_commands must have 4 entries, got {len(motor_commands)}")
        f_curve = self.physics.thrust_curve_factor
        fmax = self.max_thrust_per_motor_n if self._sag_per_s else self._fmax0
        alpha = self._alpha
        thrust = self._thrust
        cmd = self._command
        u0, u1, u2, u3 = motor_commands.tolist() if isinstance(motor_commands, np.ndarray) \
            else map(float, motor_commands)
        # NaN -> 0, then [0, 1]
        u0 = 0.0 if not u0 > 0.0 else (1.0 if u0 > 1.0 else u0)
        u1 = 0.0 if not u1 > 0.0 else (1.0 if u1 > 1.0 else u1)
        u2 = 0.0 if not u2 > 0.0 else (1.0 if u2 > 1.0 else u2)
        u3 = 0.0 if not u3 > 0.0 else (1.0 if u3 > 1.0 else u3)
        cmd[0], cmd[1], cmd[2], cmd[3] = u0, u1, u2, u3
        # relative_thrust(u, f) and the motor lag written out per motor (the same operations)
        if f_curve == 0.0:
            r0, r1, r2, r3 = u0, u1, u2, u3
        else:
            b = 1.0 - f_curve
            r0, r1 = f_curve * u0 * u0 + b * u0, f_curve * u1 * u1 + b * u1
            r2, r3 = f_curve * u2 * u2 + b * u2, f_curve * u3 * u3 + b * u3
        if self._beta < 1.0:  # the collective lags on its own: the differential does not
            mean = 0.25 * (r0 + r1 + r2 + r3)
            self._collective += self._beta * (mean - self._collective)
            d = self._collective - mean
            r0, r1, r2, r3 = max(r0 + d, 0.0), max(r1 + d, 0.0), max(r2 + d, 0.0), max(r3 + d, 0.0)
        t0, t1, t2, t3 = thrust
        thrust[0] = t0 + alpha * (fmax * r0 - t0)
        thrust[1] = t1 + alpha * (fmax * r1 - t1)
        thrust[2] = t2 + alpha * (fmax * r2 - t2)
        thrust[3] = t3 + alpha * (fmax * r3 - t3)
        self._apply_forces()
        self._fdm.run()
        self._steps += 1
        self._t = self._steps * self.dt_s
        self._read_state()

    def _apply_forces(self) -> None:
        """Net body force and moment of the rotors (thrust, torques, drag, trim) to JSBSim."""
        t0, t1, t2, t3 = self._thrust
        total = t0 + t1 + t2 + t3
        # r x F for a force -F e_z at (x, y, 0): (-y F, x F, 0); plus the reaction torque.
        # Per motor (MOTOR_DIRECTIONS) written out, the same operations in the same order.
        (x0, y0, k0), (x1, y1, k1), (x2, y2, k2), (x3, y3, k3) = self._arm_terms
        mx = my = mz = 0.0
        mx -= y0 * t0
        mx -= y1 * t1
        mx -= y2 * t2
        mx -= y3 * t3
        my += x0 * t0
        my += x1 * t1
        my += x2 * t2
        my += x3 * t3
        mz += k0 * t0
        mz += k1 * t1
        mz += k2 * t2
        mz += k3 * t3

        # Air-relative velocity in body axes drives the rotor drag.
        wn, we, wd = self._wind_now()
        vn, ve, vd = self._vel[0] - wn, self._vel[1] - we, self._vel[2] - wd
        r = self._rot
        vbx = r[0] * vn + r[3] * ve + r[6] * vd
        vby = r[1] * vn + r[4] * ve + r[7] * vd
        vbz = r[2] * vn + r[5] * ve + r[8] * vd
        tx, ty, tz = self._thrust_dir
        fx = total * (tx - self._drag_xy * vbx)
        fy = total * (ty - self._drag_xy * vby)
        fz = total * (tz - self._drag_z * vbz)
        sf, sm = self._set_force, self._set_moment
        sf[0](fx / LBF)
        sf[1](fy / LBF)
        sf[2](fz / LBF)
        sm[0](mx / LBF_FT)
        sm[1](my / LBF_FT)
        sm[2](mz / LBF_FT)

    def settle_motors(self, motor_commands: np.ndarray | list[float] | tuple[float, ...]) -> None:
        """Put the motor lag at its steady state for these commands (for airborne spawns).

        Without it, a vehicle spawned in the air starts with stopped rotors and drops while
        they spool up.
        """
        if len(motor_commands) != 4:
            raise ValueError(f"motor_commands must have 4 entries, got {len(motor_commands)}")
        for i in range(4):
            u = float(motor_commands[i])
            u = 0.0 if not u > 0.0 else (1.0 if u > 1.0 else u)
            self._command[i] = u
            self._thrust[i] = self.max_thrust_per_motor_n * relative_thrust(
                u, self.physics.thrust_curve_factor)
        self._collective = sum(self._thrust) / (4.0 * self.max_thrust_per_motor_n)
        self._apply_forces()
        if self._steps == 0:
            # JSBSim's multistep integrators start from the derivatives run_ic computed:
            # recompute them with the rotor forces in place.
            self._fdm.run_ic()
            self._read_state()
        self._truth = None

    @property
    def max_thrust_per_motor_n(self) -> float:
        """True maximum thrust of one motor now (N), battery sag included."""
        return self._fmax0 * max(0.05, 1.0 - self._sag_per_s * self._t)

    # ---------------------------------------------------------------- faults at run time

    def set_payload_kg(self, payload_kg: float) -> None:
        """Add (or remove) mass at the CG in flight: the "heavier vehicle" fault at run time.

        Only the true mass changes (the autopilot's hover parameter does not), like
        `PhysicsConfig.mass_scale` at start-up.
        """
        kg = float(payload_kg)
        if not math.isfinite(kg) or kg < 0 or kg > 10 * self._base_mass_kg:
            raise ValueError(f"payload must be between 0 and 10x the vehicle mass, got {payload_kg!r}")
        self._set_payload(kg / 0.45359237)
        self.mass_kg = self._base_mass_kg + kg
        self._truth = None

    def set_wind(self, wind_ned_m_s, gust_std_m_s: float | None = None) -> None:
        """Change the steady wind (NED, m/s) and optionally the gust strength in flight."""
        w = np.asarray(wind_ned_m_s, dtype=float).reshape(-1)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise ValueError(f"wind must be three finite numbers (NED m/s), got {wind_ned_m_s!r}")
        self._wind_steady = tuple(float(v) for v in w)
        if gust_std_m_s is not None:
            g = float(gust_std_m_s)
            if not math.isfinite(g) or g < 0:
                raise ValueError(f"gust std must be >= 0, got {gust_std_m_s!r}")
            self._gust_b = g * math.sqrt(1.0 - self._gust_a**2)

    def _wind_now(self) -> tuple[float, float, float]:
        w = self._wind_steady
        if self._gust_b == 0.0:
            return w
        if self._gust_i >= len(self._gust_noise):
            # Draw gust noise in blocks: one RNG call per 4096 steps keeps the step cheap.
            self._gust_noise = self._world_rng.standard_normal((4096, 3))
            self._gust_i = 0
        n = self._gust_noise[self._gust_i]
        self._gust_i += 1
        g = self._gust
        a, b = self._gust_a, self._gust_b
        for i in range(3):
            g[i] = a * g[i] + b * float(n[i])
        return (w[0] + g[0], w[1] + g[1], w[2] + g[2])

    def _read_state(self) -> None:
        # the sixteen property getters (see __init__), unpacked and called one by one
        # (cheaper than a comprehension: this runs every physics step)
        g0, g1, g2, g3, g4, g5, g6, g7, g8, g9, g10, g11, g12, g13, g14, g15 = self._get
        h, m_ = self._ecef_home, self._ecef_to_ned
        ft = FT
        ex, ey, ez = g0() * ft - h[0], g1() * ft - h[1], g2() * ft - h[2]
        self._pos = (
            m_[0] * ex + m_[1] * ey + m_[2] * ez,
            m_[3] * ex + m_[4] * ey + m_[5] * ez,
            m_[6] * ex + m_[7] * ey + m_[8] * ez,
        )
        self._vel = (g3() * ft, g4() * ft, g5() * ft)
        q = quat_from_euler(g6(), g7(), g8())
        if q[0] < 0:  # one sign for the same attitude (w >= 0), as PX4 reports it
            q = (-q[0], -q[1], -q[2], -q[3])
        self._quat = q
        self._rot = _rotation_from_quat(q)
        self._rates = (g9(), g10(), g11())
        m = self.mass_kg
        self._sf = (g12() * LBF / m, g13() * LBF / m, g14() * LBF / m)
        self._on_ground = abs(g15()) > 1e-9
        self._truth: TruthState | None = None

    # ---------------------------------------------------------------- outputs

    @property
    def t_s(self) -> float:
        return self._t

    def truth(self) -> TruthState:
        """Ground truth after the last step (cached until the next step)."""
        if self._truth is None:
            r = self._rot
            sx, sy, sz = self._sf
            g = self._gust
            w = self._wind_steady
            # One flat tuple of floats; the arrays are made only if someone asks (TruthState).
            self._truth = TruthState.from_floats(self._t, (
                *self._pos, *self._vel, *self._quat, *self._rates,
                r[0] * sx + r[1] * sy + r[2] * sz,
                r[3] * sx + r[4] * sy + r[5] * sz,
                r[6] * sx + r[7] * sy + r[8] * sz + self.gravity_m_s2,
                sx, sy, sz, *self._thrust, *self._command,
                w[0] + g[0], w[1] + g[1], w[2] + g[2],
            ), self._on_ground)
        return self._truth

    def geodetic(self) -> tuple[float, float, float]:
        """(latitude deg, longitude deg, altitude above mean sea level m) of the vehicle,
        for GPS-like messages (GLOBAL_POSITION_INT, GPS_RAW_INT)."""
        fdm = self._fdm
        return (fdm["position/lat-geod-deg"], fdm["position/long-gc-deg"],
                fdm["position/h-sl-meters"])

    def true_hover_thrust(self) -> float:
        """Normalized collective (all motors equal) that holds the true mass in level hover."""
        needed = self.mass_kg * self.gravity_m_s2 / -self._thrust_dir[2]
        relative = needed / (4.0 * self.max_thrust_per_motor_n)
        if relative >= 1.0:
            return 1.0
        return command_for_relative_thrust(relative, self.physics.thrust_curve_factor)

    # ---------------------------------------------------------------- IMU

    def imu(self) -> ImuSample:
        """A noisy, biased IMU sample of the current state (draws from the IMU's RNG)."""
        th = self._thrust
        vib = (th[0] + th[1] + th[2] + th[3]) / (self.mass_kg * self.gravity_m_s2)
        return self._imu.sample(self._t, self._pos[2], self._sf, self._rates, self._rot, vib)


def _rotation_from_quat(q: tuple[float, float, float, float]) -> tuple[float, ...]:
    """Row-major body->NED rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )
