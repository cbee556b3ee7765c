"""`pip install .` (a real wheel, not editable) gives a working `ibvs` anywhere.

Builds the wheel from a copy of the source tree, installs it with no dependencies into a
fresh venv that sees this interpreter's site-packages for numpy, JSBSim and the rest (no
network needed past the build backend), and runs the commands from an empty folder with no
PYTHONPATH, so nothing can come from the source tree: the default configs, the JSBSim
aircraft and the extra MAVLink dialect must all come from the wheel.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import sysconfig
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

REPO = Path(__file__).resolve().parents[2]
NOT_SOURCE = shutil.ignore_patterns(".git", ".venv", "out", "build", "dist", "*.egg-info",
                                    "__pycache__", ".pytest_cache", ".ruff_cache",
                                    ".hypothesis", "*.tlog")


@dataclass(frozen=True)
class Installed:
    """The wheel installed into `venv`, run with `env` from folders under `work`."""

    wheel: Path
    venv: Path
    env: dict[str, str]
    work: Path

    def run(self, *argv: str, cwd: Path, timeout_s: float = 300.0,
            program: str = "ibvs") -> subprocess.CompletedProcess[str]:
        cwd.mkdir(parents=True, exist_ok=True)
        return subprocess.run([str(self.venv / "bin" / program), *argv], cwd=cwd, env=self.env,
                              capture_output=True, text=True, timeout=timeout_s)

    def empty_dir(self, name: str) -> Path:
        path = self.work / name
        path.mkdir(parents=True)
        return path


def _check(proc: subprocess.CompletedProcess[str], code: int = 0) -> str:
    assert proc.returncode == code, (
        f"exit {proc.returncode}, expected {code}\n--- stdout\n{proc.stdout[-4000:]}"
        f"\n--- stderr\n{proc.stderr[-4000:]}")
    return proc.stdout


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Installed:
    tmp = tmp_path_factory.mktemp("wheel")
    # No PYTHONPATH anywhere: a source tree on it would satisfy `pip install` and the imports.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    src = tmp / "src"
    shutil.copytree(REPO, src, ignore=NOT_SOURCE)  # the build writes build/ and egg-info
    dist = tmp / "dist"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet",
                            "--wheel-dir", str(dist), str(src)],
                           capture_output=True, text=True, timeout=600, env=env)
    _check(build)
    (wheel,) = dist.glob("ibvs_companion-*.whl")

    venv = tmp / "venv"
    _check(subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)],
                          capture_output=True, text=True, timeout=120, env=env))
    python = venv / "bin" / "python"
    _check(subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install",
                           "--quiet", "--no-deps", "--no-index", "--force-reinstall", str(wheel)],
                          capture_output=True, text=True, timeout=300, env=env))
    # The dependencies: this interpreter's site folders, appended after the venv's own (a
    # plain path line, so an editable install's finder in them is not run).
    venv_site = Path(_check(subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, timeout=60, env=env)).strip())
    ours = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"],
            *(p for p in sys.path if Path(p).name in ("site-packages", "dist-packages"))}
    (venv_site / "zz_test_dependencies.pth").write_text("\n".join(sorted(ours)) + "\n")

    env.update(IBVS_CACHE_DIR=str(tmp / "cache"), IBVS_CONTROL_SOCKET=str(tmp / "ctl.sock"),
               MPLBACKEND="Agg")
    return Installed(wheel=wheel, venv=venv, env=env, work=tmp / "work")


def test_the_wheel_carries_the_configs_and_data_files(installed):
    names = set(zipfile.ZipFile(installed.wheel).namelist())
    for path in sorted((REPO / "configs").glob("*.toml")):
        assert f"companion/configs/{path.name}" in names
    assert "sim/physics/aircraft/ibvs_quad/ibvs_quad.xml" in names
    assert "sim/mavlink_io/ibvs_extra.xml" in names
    assert not any(n.startswith(("tests/", "configs/")) for n in names)


def test_the_installed_package_finds_its_data_in_the_venv(installed):
    probe = ("import json, companion, sim\n"
             "from companion.config import CONFIG_DIR\n"
             "from sim.physics.multicopter import AIRCRAFT_DIR\n"
             "from sim.mavlink_io import extra_dialect\n"
             "print(json.dumps({'companion': companion.__file__, 'sim': sim.__file__,\n"
             "    'configs': str(CONFIG_DIR), 'aircraft': str(AIRCRAFT_DIR),\n"
             "    'extra_dialect': extra_dialect.load() is not None}))\n")
    out = _check(installed.run("-c", probe, cwd=installed.empty_dir("probe"), program="python"))
    found = json.loads(out)
    venv = str(installed.venv.resolve())
    for key in ("companion", "sim", "configs", "aircraft"):
        assert str(Path(found[key]).resolve()).startswith(venv), (key, found[key])
    assert {p.name for p in Path(found["configs"]).glob("*.toml")} == {
        p.name for p in (REPO / "configs").glob("*.toml")}
    assert found["extra_dialect"]


def test_ibvs_paper_from_an_empty_folder(installed):
    cwd = installed.empty_dir("paper")
    _check(installed.run("paper", "--duration", "5", "--out", "X", cwd=cwd))
    out = cwd / "X"
    summary = json.loads((out / "summary.json").read_text())
    assert summary  # the run's figures of merit
    rows = (out / "paper_run.csv").read_text().splitlines()
    assert rows[0].startswith("t,")
    assert float(rows[-1].split(",")[0]) == pytest.approx(5.0, abs=0.2)  # the whole 5 s
    assert len(list(out.glob("*.png"))) >= 4


@pytest.mark.parametrize("command", ["sim", "run", "demo", "bench"])
def test_ibvs_help_of_the_programs(installed, command):
    out = _check(installed.run(command, "--help", cwd=installed.empty_dir(f"help-{command}")))
    assert f"usage: ibvs {command}" in out


def test_ibvs_sim_flies_a_few_seconds_on_its_packaged_defaults(installed):
    cwd = installed.empty_dir("sim")
    udp = [_free_port(socket.SOCK_DGRAM) for _ in range(4)]
    sets = [f"links.api.bind_port={udp[0]}", f"links.api.remote_port={udp[1]}",
            f"links.gcs.bind_port={udp[2]}", f"links.gcs.remote_port={udp[3]}",
            "links.tcp_port=0", f"frames.port={_free_port(socket.SOCK_STREAM)}",
            "frames.mjpeg_port=0"]
    _check(installed.run("sim", "--speed", "20", "--duration", "3", "--no-camera", "--log",
                         "truth", *(a for s in sets for a in ("--set", s)), cwd=cwd,
                         timeout_s=120))
    (truth,) = (cwd / "truth").rglob("truth.csv")
    assert len(truth.read_text().splitlines()) > 100  # 100 Hz rows over 3 s


def test_ibvs_bench_json_is_json_alone_on_stdout(installed):
    out = _check(installed.run("bench", "--json", "--only", "control", "--repeats", "50",
                               cwd=installed.empty_dir("bench")))
    figures = json.loads(out)
    assert figures["control_step_4_targets"]["n"] == 50


def test_ibvs_demo_flies_and_converges_from_an_empty_folder(installed):
    cwd = installed.empty_dir("demo")
    out = _check(installed.run("demo", "--out", "flight", "--wall-limit", "500", cwd=cwd,
                               timeout_s=600))
    assert "converged" in out
    summary = json.loads((cwd / "flight" / "summary.json").read_text())
    assert summary["converged"] is True
    assert (cwd / "flight" / "truth" / "truth.csv").is_file()
    assert len(list((cwd / "flight").glob("fig*.png"))) >= 4
