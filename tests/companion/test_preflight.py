"""Pre-flight rules (companion/preflight.py) and `ibvs check` against the fake autopilot."""

from __future__ import annotations

import math

import pytest

from companion import preflight
from companion.cli import main
from companion.dialect import Dialect
from companion.preflight import (
    Finding,
    StreamSample,
    ardupilot_engage_blockers,
    check_ardupilot_params,
    check_blobs,
    check_camera,
    check_heartbeat,
    check_px4_params,
    check_streams,
    check_system_id,
    failed,
)

try:
    from tests.companion.fake_autopilot import FakeAutopilot, free_udp_port
except ImportError:  # pragma: no cover
    from fake_autopilot import FakeAutopilot, free_udp_port

pytestmark = pytest.mark.timeout(60)

GOOD_PX4 = {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 4, "MPC_THR_HOVER": 0.5}
GOOD_AP = {"GUID_OPTIONS": 8, "GUID_TIMEOUT": 1.0, "ATC_ANGLE_BOOST": 0, "MOT_THST_HOVER": 0.4}


def _sev(findings: list[Finding], word: str) -> str:
    hits = [f.severity for f in findings if word in f.message]
    assert hits, f"no finding mentions {word}: {findings}"
    return hits[0]


def test_good_px4_params_pass():
    out = check_px4_params(GOOD_PX4, config_hover=0.5)
    assert not failed(out) and all(f.severity == "ok" for f in out)


@pytest.mark.parametrize("value,severity", [(0.0, "fail"), (0.1, "fail"), (0.2, "ok"),
                                            (1.0, "ok"), (2.0, "ok"), (5.0, "fail")])
def test_com_of_loss_t_bounds(value, severity):
    out = check_px4_params({**GOOD_PX4, "COM_OF_LOSS_T": value})
    assert _sev(out, "COM_OF_LOSS_T") == severity


@pytest.mark.parametrize("action,severity", [(4, "ok"), (1, "ok"), (6, "fail"), (7, "fail"),
                                             (2, "fail"), (0, "warn"), (5, "warn"),
                                             (3, "warn"), (42, "fail")])
def test_offboard_loss_action(action, severity):
    out = check_px4_params({**GOOD_PX4, "COM_OBL_RC_ACT": action}, position_available=False)
    assert _sev(out, "COM_OBL_RC_ACT") == severity


def test_position_based_loss_action_is_fine_with_a_position_estimate():
    out = check_px4_params({**GOOD_PX4, "COM_OBL_RC_ACT": 5}, position_available=True)
    assert _sev(out, "COM_OBL_RC_ACT") == "ok"


def test_terminate_on_loss_says_the_vehicle_falls():
    out = check_px4_params({**GOOD_PX4, "COM_OBL_RC_ACT": 6})
    bad = [f for f in out if f.severity == "fail"][0]
    assert "falls" in bad.message and "4 (Land)" in bad.fix


def test_hover_thrust_plausibility_and_mismatch():
    assert _sev(check_px4_params({**GOOD_PX4, "MPC_THR_HOVER": 0.95}), "MPC_THR_HOVER") == "fail"
    assert _sev(check_px4_params(GOOD_PX4, config_hover=0.3), "MPC_THR_HOVER") == "warn"
    assert _sev(check_px4_params(GOOD_PX4, config_hover=0.45), "MPC_THR_HOVER") == "ok"


def test_unreadable_params_fail():
    out = check_px4_params({})
    assert sum(f.severity == "fail" for f in out) == 3
    assert "could not read" in out[0].message


def test_good_ardupilot_params_pass():
    assert all(f.severity == "ok" for f in check_ardupilot_params(GOOD_AP, config_hover=0.4))


@pytest.mark.parametrize("opts,severity", [(0, "fail"), (8, "ok"), (9, "ok"), (4, "fail"),
                                           (12, "ok")])
def test_guid_options_bit_3(opts, severity):
    out = check_ardupilot_params({**GOOD_AP, "GUID_OPTIONS": opts})
    assert _sev(out, "GUID_OPTIONS") == severity
    if severity == "fail":
        assert f"GUID_OPTIONS = {opts | 8}" in [f for f in out if f.severity == "fail"][0].fix


@pytest.mark.parametrize("timeout,severity", [(0.05, "fail"), (0.5, "ok"), (3.0, "ok"),
                                              (5.0, "fail")])
def test_guid_timeout(timeout, severity):
    assert _sev(check_ardupilot_params({**GOOD_AP, "GUID_TIMEOUT": timeout}),
                "GUID_TIMEOUT") == severity


def test_angle_boost_off_or_compensated():
    on = {**GOOD_AP, "ATC_ANGLE_BOOST": 1}
    assert _sev(check_ardupilot_params(on), "ATC_ANGLE_BOOST") == "fail"
    assert _sev(check_ardupilot_params(on, compensate_angle_boost=True),
                "ATC_ANGLE_BOOST") == "ok"


def test_engage_blockers():
    assert ardupilot_engage_blockers(8, 0) == []
    assert ardupilot_engage_blockers(8, 1, compensate_angle_boost=True) == []
    reasons = ardupilot_engage_blockers(0, 1)
    assert len(reasons) == 2 and "climb rate" in reasons[0] and "ATC_ANGLE_BOOST" in reasons[1]
    assert "could not be read" in ardupilot_engage_blockers(None, None)[0]


def test_streams():
    out = check_streams([StreamSample("ATTITUDE", 100, 98, True),
                         StreamSample("HIGHRES_IMU", 100, 50, True),
                         StreamSample("ODOMETRY", 10, 0, False),
                         StreamSample("EXTENDED_SYS_STATE", 2, 0.0, None)])
    assert [f.severity for f in out] == ["ok", "fail", "fail", "fail"]
    assert "50 Hz" in out[1].message and "refused" in out[2].message
    assert "no EXTENDED_SYS_STATE is arriving" in out[3].message


def test_heartbeat():
    assert failed(check_heartbeat(None, None, None, None, None, math.inf))
    ok = check_heartbeat(Dialect.PX4, 1, "AUTO.LOITER", False, "STANDBY", 0.2)
    assert not failed(ok) and "PX4 autopilot, system 1" in ok[0].message
    assert failed(check_heartbeat(Dialect.PX4, 1, "AUTO.LOITER", False, "CRITICAL", 0.2))
    assert failed(check_heartbeat(Dialect.ARDUPILOT, 1, "LOITER", False, "STANDBY", 4.0))
    armed = check_heartbeat(Dialect.PX4, 1, "AUTO.LOITER", True, "ACTIVE", 0.2)
    assert [f.severity for f in armed] == ["ok", "warn"]


def test_camera_and_blobs():
    assert failed(check_camera("0", "cannot open camera 0", 0, 0.0, None, (640, 480), 25))
    assert failed(check_camera("0", None, 5, 0.2, (1280, 720), (640, 480), 25))
    slow = check_camera("0", None, 10, 0.9, (640, 480), (640, 480), 25)  # 10 Hz
    assert [f.severity for f in slow] == ["warn"]
    good = check_camera("0", None, 26, 1.0, (640, 480), (640, 480), 25)
    assert good[0].severity == "ok" and "25.0 frames/s" in good[0].message
    assert check_blobs(4, 4, 4, "4/4")[0].severity == "ok"
    assert check_blobs(3, 4, 3, "3/4 found")[0].severity == "warn"
    assert check_blobs(2, 4, 4, "2/4 found, missing red")[0].severity == "fail"


def test_missing_blobs_on_the_ground_are_a_warning_in_the_air_a_failure():
    # on the floor the camera rarely sees the pattern (a SITL's vehicle rests on top of it)
    ground = check_blobs(0, 4, 4, "0/4 targets found", on_ground=True)
    assert [f.severity for f in ground] == ["warn"] and "on the ground" in ground[0].message
    assert check_blobs(0, 4, 4, "0/4 targets found", on_ground=False)[0].severity == "fail"


def test_without_a_configured_hover_only_the_autopilots_value_is_judged():
    # hover_thrust_source = "autopilot": check.py passes no config value to compare with
    assert _sev(check_ardupilot_params({**GOOD_AP, "MOT_THST_HOVER": 0.37}),
                "MOT_THST_HOVER") == "ok"
    assert _sev(check_ardupilot_params({**GOOD_AP, "MOT_THST_HOVER": 0.05}),
                "MOT_THST_HOVER") == "fail"


def test_the_system_id_is_named_as_each_current_release_names_it():
    assert check_system_id(Dialect.ARDUPILOT, 1, 1)[0].severity == "ok"
    wrong = check_system_id(Dialect.ARDUPILOT, 1, 2)[0]
    assert wrong.severity == "fail" and "MAV_SYSID" in wrong.message  # ArduCopter 4.7
    wrong = check_system_id(Dialect.PX4, 2, 1)[0]
    assert wrong.severity == "fail" and "MAV_SYS_ID" in wrong.message and "2" in wrong.message


def test_lines_read_like_a_checklist():
    f = Finding("params", "fail", "GUID_OPTIONS = 0: bad", "set GUID_OPTIONS = 8")
    assert f.line().startswith("FAIL params") and "-> set GUID_OPTIONS = 8" in f.line()


def test_blob_check_on_synthetic_frames():
    from companion.cli_commands.check import _load_config, blob_checks
    from companion.vision.synthetic import pattern_blobs, render_frame
    cfg, problem = _load_config(None)
    assert cfg is not None, problem
    w, h = cfg.camera.width_px, cfg.camera.height_px
    blobs = pattern_blobs(cfg.targets, (w / 2, h / 2), 250.0 / 1.5)
    frames = [render_frame(w, h, blobs, seed=i) for i in range(3)]
    assert blob_checks(cfg, frames, (w, h))[0].severity == "ok"
    empty = [render_frame(w, h, [], seed=1)]
    assert blob_checks(cfg, empty, (w, h))[0].severity == "fail"

# ------------------------------------------------------------------- ibvs check, e2e


@pytest.fixture(autouse=True)
def no_companion(monkeypatch, tmp_path):
    monkeypatch.setenv("IBVS_CONTROL_SOCKET", str(tmp_path / "none.sock"))


def test_check_px4_fake_passes_with_safe_params(capsys):
    port = free_udp_port()
    with FakeAutopilot(port, "px4") as fake:
        fake.params["COM_OBL_RC_ACT"][0] = 4
        rc = main(["check", "--no-camera", "--measure", "0.6",
                   "--connect", f"udpin:127.0.0.1:{port}"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "ATTITUDE_QUATERNION at" in out and "COM_OBL_RC_ACT = 4 (Land" in out
    assert "pre-flight check passed" in out


def test_check_ardupilot_fake_refuses_default_params(capsys):
    port = free_udp_port()
    with FakeAutopilot(port, "ardupilot"):
        rc = main(["check", "--no-camera", "--measure", "0.6",
                   "--connect", f"udpin:127.0.0.1:{port}"])
    out = capsys.readouterr().out
    assert rc == 3
    assert "climb-rate" in out and "ATC_ANGLE_BOOST" in out and "CHECK FAILED" in out


def test_check_without_autopilot(capsys):
    rc = main(["check", "--no-camera", "--wait", "0.3",
               "--connect", f"udpin:127.0.0.1:{free_udp_port()}"])
    assert rc == 5
    assert "no autopilot HEARTBEAT" in capsys.readouterr().out


def test_check_camera_unreachable(capsys):
    rc = main(["check", "--no-link", "--camera", f"sim://127.0.0.1:{free_udp_port()}"])
    out = capsys.readouterr().out
    assert rc == 3 and "FAIL camera" in out and "OK   calibration" in out


def test_check_bad_config(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[service]\nlink_urll = 'x'\n")
    assert main(["check", "--config", str(bad)]) == 2
    assert "link_urll" in capsys.readouterr().err


def test_preflight_param_lists():
    assert preflight.params_for(Dialect.PX4) == ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER")
    assert "GUID_OPTIONS" in preflight.params_for(Dialect.ARDUPILOT)

# ---------------------------------------------------------------------------- deploy/


def test_deploy_example_config_is_valid():
    from pathlib import Path

    from companion.service.config import load_companion_config
    path = Path(__file__).resolve().parents[2] / "deploy" / "companion.example.toml"
    cfg = load_companion_config(path)
    assert cfg.service.link_url.startswith("/dev/")  # a serial link on a real vehicle
    assert cfg.service.setpoint_rate_hz >= max(20.0, cfg.camera.rate_hz)


def test_deploy_unit_runs_check_then_the_service():
    from pathlib import Path
    unit = (Path(__file__).resolve().parents[2] / "deploy" / "ibvs-companion.service").read_text()
    assert "ExecStartPre=/opt/ibvs/bin/ibvs check" in unit
    assert "ExecStart=/opt/ibvs/bin/ibvs run --config /etc/ibvs/companion.toml" in unit
    assert "User=ibvs" in unit and "RuntimeDirectoryMode=0700" in unit


def test_check_never_shares_a_bound_udp_port(capsys):
    import socket
    port = free_udp_port()
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    holder.bind(("127.0.0.1", port))
    try:
        assert main(["check", "--no-camera", "--connect", f"udpin:127.0.0.1:{port}"]) == 5
    finally:
        holder.close()
    assert "already in use by another process" in capsys.readouterr().out
