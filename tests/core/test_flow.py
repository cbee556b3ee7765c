"""The discrete image-flow estimate of W against the exact W = V/d along known trajectories.

The requirement: error at most 5 % of |W| in every component, over one 25 Hz camera period,
at the paper's speeds and at a few metres of height. An estimate from frames k-1 and k belongs
to the midpoint of the two exposures (a central difference), so it is compared with the exact
W there. Q's depth direction is nearly singular (about 4 (r/d)^2 for the 0.25 m pattern), so
the depth component is checked on its own as well.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.core.features import E3, features_at
from companion.core.flow import LowPassFilter, flow_body, flow_inertial

POINTS = np.array([[0.25, 0, 0], [0, 0.25, 0], [-0.25, 0, 0], [0, -0.25, 0]], float)
DT = 1 / 25


def trajectory(t, xi0, v, rotvec0, omega):
    """Constant inertial velocity; constant body rate: R(t) = R0 exp(t Omega_x)."""
    xi = xi0 + v * t
    R = Rotation.from_rotvec(rotvec0).as_matrix() @ Rotation.from_rotvec(omega * t).as_matrix()
    return xi, R


def exact_W_body(t, xi0, v, rotvec0, omega):
    xi, R = trajectory(t, xi0, v, rotvec0, omega)
    return R.T @ v / -xi[2]


CASES = [
    # (start position, inertial velocity m/s, initial attitude rotvec, body rates rad/s)
    (np.array([2.0, 1.5, -3.0]), np.array([-0.3, -0.2, 0.0]), np.zeros(3), np.zeros(3)),
    (np.array([2.0, 1.5, -3.0]), np.array([-0.15, -0.1, -0.1]), np.zeros(3), np.zeros(3)),
    (np.array([0.5, -0.5, -1.0]), np.array([0.2, 0.0, 0.05]), np.zeros(3), np.zeros(3)),
    (np.array([1.0, 1.0, -5.0]), np.array([0.5, -0.3, 0.0]), np.zeros(3), np.zeros(3)),
    (np.array([0.0, 0.0, -2.0]), np.array([0.0, 0.0, 0.3]), np.zeros(3), np.zeros(3)),
    (np.array([2.0, 1.5, -3.0]), np.array([-0.3, -0.2, 0.05]), np.array([0.1, -0.1, 0.2]), np.array([0.3, -0.2, 0.1])),
    (np.array([-1.0, 2.0, -4.0]), np.array([0.4, -0.4, -0.1]), np.array([-0.15, 0.1, 1.0]), np.array([-0.2, 0.25, 0.3])),
]


def _frames(case, k):
    xi0, v, rv0, om = case
    out = []
    for t in (k * DT - DT, k * DT):
        xi, R = trajectory(t, xi0, v, rv0, om)
        out.append((features_at(POINTS, xi, R), R))
    return out


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("form", ["inertial", "body"])
def test_flow_error_within_5_percent_per_component(case, form):
    xi0, v, rv0, om = case
    for k in (1, 10, 25):
        (fp, Rp), (fc, Rc) = _frames(case, k)
        if form == "inertial":
            est = flow_inertial(fp.q, Rp, fp.Q, fc.q, Rc, fc.Q, DT, t_curr=k * DT)
            W_est = est.in_body(trajectory(est.t_s, *case)[1])
        else:
            est = flow_body(fp.q, fp.Q, fc.q, fc.Q, om, DT, t_curr=k * DT)
            W_est = est.W_body
        W_true = exact_W_body(est.t_s, xi0, v, rv0, om)
        err = np.abs(W_est - W_true)
        assert np.all(err <= 0.05 * np.linalg.norm(W_true)), (form, k, W_est, W_true)


def test_depth_component_of_flow_is_accurate_far_from_the_pattern():
    """At 5 m the depth eigenvalue of Q is ~0.01: any first-order error would be amplified."""
    case = (np.array([1.0, 1.0, -5.0]), np.array([0.3, -0.2, -0.05]), np.zeros(3), np.zeros(3))
    (fp, Rp), (fc, Rc) = _frames(case, 5)
    assert np.linalg.eigvalsh(fc.Q)[0] < 0.02
    est = flow_inertial(fp.q, Rp, fp.Q, fc.q, Rc, fc.Q, DT, t_curr=5 * DT)
    W_true = exact_W_body(est.t_s, *case)
    assert abs(est.W_body[2] - W_true[2]) <= 0.01 * abs(W_true[2])


def test_literal_reading_is_first_order_and_fails_the_depth_component():
    """The newest-frame Q of the most literal reading leaves an error the depth row amplifies."""
    case = CASES[3]
    (fp, _), (fc, _) = _frames(case, 5)
    lit = flow_body(fp.q, fp.Q, fc.q, fc.Q, np.zeros(3), DT, literal=True, t_curr=5 * DT)
    W_true = exact_W_body(lit.t_s, *case)
    err = np.abs(lit.W_body - W_true)
    assert err[2] > 0.05 * np.linalg.norm(W_true)


def test_inertial_form_needs_no_gyro_and_body_form_does():
    case = CASES[6]
    (fp, Rp), (fc, Rc) = _frames(case, 3)
    est = flow_body(fp.q, fp.Q, fc.q, fc.Q, np.zeros(3), DT, t_curr=3 * DT)  # gyro ignored
    W_true = exact_W_body(est.t_s, *case)
    assert np.linalg.norm(est.W_body - W_true) > 0.5 * np.linalg.norm(W_true)


def test_lowpass_passes_dc_and_attenuates_frame_rate_noise():
    lp = LowPassFilter(2.0)
    rng = np.random.default_rng(0)
    out = [lp.update(np.array([1.0, 0, 0]) + rng.normal(0, 0.1, 3), k * DT) for k in range(500)]
    tail = np.array(out[100:])
    assert abs(tail[:, 0].mean() - 1.0) < 0.02
    assert tail[:, 1].std() < 0.05


def test_eta_direction_sanity():
    f = features_at(POINTS, np.array([0, 0, -2.0]), np.eye(3))
    assert np.all(f.cos_alpha > 0) and f.q @ E3 > 0
