"""`ibvs sim` as a user runs it: prints where to connect, logs ground truth, clean errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from standin_harness import free_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]


def _config(tmp_path: Path) -> Path:
    path = tmp_path / "sim.toml"
    default = Path(__file__).resolve().parents[2] / "configs" / "sim_default.toml"
    path.write_text(f"""include = ["{default}"]
[links]
tcp_port = 0
[links.api]
bind_port = 0
remote_port = {free_port()}
[links.gcs]
bind_port = 0
remote_port = {free_port()}
[frames]
port = 0
mjpeg_port = 0
""")
    return path


def _ibvs(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_ibvs_sim_runs_prints_where_to_connect_and_logs(tmp_path):
    cfg = _config(tmp_path)
    log = tmp_path / "log"
    proc = _ibvs("sim", "--config", str(cfg), "--lockstep", "--duration", "2", "--seed", "3",
                 "--log", str(log), "--dialect", "ardupilot", "--no-position")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "ardupilot dialect" in out and "API link: sends to udp 127.0.0.1:" in out
    assert "GCS link" in out and "ground truth:" in out
    rows = (log / "truth.csv").read_text().splitlines()
    assert rows[0].startswith("t_s,x_m,y_m,z_m,qw")
    assert len(rows) == 1 + 200  # 2 s at 100 rows/s
    assert rows[-1].split(",")[0] == "2.0000"


@pytest.mark.parametrize("args, message", [
    (["--config", "/nonexistent/sim.toml"], "no such config file"),
    (["--speed", "-2"], "--speed must be a positive number"),
    (["--duration", "0"], "--duration must be a positive number"),
    (["--frames-encoding", "h264"], "argument --frames-encoding: invalid choice: 'h264'"),
])
def test_ibvs_sim_bad_input_is_a_clear_error(args, message):
    proc = _ibvs("sim", *args)
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr


def test_set_overrides_any_config_value_with_validation():
    from companion.config import ConfigError
    from sim.command import apply_overrides
    from sim.config import load_sim_config

    cfg = apply_overrides(load_sim_config(), [
        "faults.mavlink_loss=0.25", "physics.mass_scale=1.3", 'faults.occlude_blobs=["red"]',
        "faults.occlude_end_s=2", "autopilot.dialect=ardupilot", "links.api.bind_port=0"])
    assert cfg.faults.mavlink_loss == 0.25 and cfg.physics.mass_scale == 1.3
    assert cfg.faults.occlude_blobs == ["red"] and cfg.autopilot.dialect == "ardupilot"
    assert cfg.links.api.bind_port == 0
    with pytest.raises(ConfigError, match="faults.mavlink_loss"):
        apply_overrides(cfg, ["faults.mavlink_loss=3"])
    with pytest.raises(ValueError, match="TABLE.KEY=VALUE"):
        apply_overrides(cfg, ["mavlink_loss"])
