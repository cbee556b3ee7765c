"""The stand-in depends on the companion only through what a real autopilot and camera share
with it (docs/STANDIN.md, "An independent oracle"): the wire and the configuration schemas
that describe the world. Its physics, motors, camera projection and rotations are its own, so
a convention error in the companion's models cannot cancel out in a closed-loop test.

Every `import companion...` anywhere under sim/ (module level or inside a function) must be
on the allow-list, or be a listed exception with its reason; a listed exception that no
longer occurs is an error too, so the list stays true."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SIM = REPO / "sim"

# What a real autopilot and camera share with the companion.
ALLOWED = {
    "companion": "the package itself (sim/demo/child_env.py: its import path for the children)",
    "companion.config": "the configuration schemas of the world: pattern, camera calibration, "
                        "vehicle, limits, and TOML loading",
    "companion.dialect": "the autopilot dialect, as HEARTBEAT.autopilot carries it",
    "companion.link.modes": "the autopilots' flight-mode numbers, as HEARTBEAT.custom_mode "
                            "carries them (docs/WIRE.md)",
    "companion.wire.lockstep": "the lockstep protocol's messages (docs/LOCKSTEP.md)",
    "companion.io.frame_protocol": "the frame wire format, raw or JPEG (docs/FRAME_PROTOCOL.md)",
}

# (file or folder under sim/, companion module or package) -> why it may import it.
EXCEPTIONS = {
    ("sim/paper/", "companion.core"):
        "`ibvs paper` reproduces the paper's own equations with the companion's core",
    ("sim/paper/", "companion.plotting"): "`ibvs paper` draws the paper's figures",
    ("sim/demo/", "companion.client"):
        "the demo's plan operates the companion through its control socket, as a person does",
    ("sim/demo/", "companion.cli_commands.outcomes"): "the plan reports outcomes as `ibvs` does",
    ("sim/demo/", "companion.link.mavlink_link"): "the plan's command results (a result type)",
    ("sim/demo/", "companion.link.signing"):
        "the orchestrator signs its GCS link with the flight's passphrase",
    ("sim/demo/", "companion.service.flight_log"): "the analysis reads the companion's log to score",
    ("sim/demo/", "companion.plotting"): "the demo draws the paper's figures from the logs",
    ("sim/sweep/scenario.py", "companion.core.camera_model"):
        "the campaign draws start poses the companion's camera can see the pattern from "
        "(planning the scenarios, not simulating them)",
    ("sim/sweep/scenario.py", "companion.core.disc_projection"): "the same draw",
    ("sim/sweep/variants.py", "companion.service.config"):
        "a study's variant is loaded by the companion's own config schema before it flies",
    ("sim/camera/__init__.py", "companion.io.mjpeg"):
        "the live view for people (MJPEG over HTTP): a transport, no companion maths",
    ("sim/camera_feed.py", "companion.io.mjpeg"): "the same live view",
    ("sim/follow.py", "companion.io.mjpeg"): "the same live view",
    ("sim/camera/bench.py", "companion.io.camera_sources"):
        "the frame-transport bench times delivery into the companion's reader",
}


def _module_of(node: ast.ImportFrom, name: str) -> str:
    """`from a.b import c`: a.b.c when that is a module or package of the repo, else a.b."""
    base = node.module or ""
    candidate = f"{base}.{name}"
    path = REPO / Path(*candidate.split("."))
    return candidate if path.with_suffix(".py").exists() or path.is_dir() else base


def companion_imports(source: str) -> set[str]:
    """Every companion module a Python source imports, anywhere in it."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.update(_module_of(node, alias.name) for alias in node.names)
    return {m for m in found if m == "companion" or m.startswith("companion.")}


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _excused(rel: str, module: str) -> tuple[str, str] | None:
    for where, package in EXCEPTIONS:
        if (rel == where or (where.endswith("/") and rel.startswith(where))) and _within(
                module, package):
            return where, package
    return None


def test_the_import_walk_sees_every_form():
    source = ("import companion.core.law\nfrom companion.core import quaternion\n"
              "from companion.config import CameraConfig\n"
              "def f():\n    from companion.link import modes\n")
    assert companion_imports(source) == {"companion.core.law", "companion.core.quaternion",
                                         "companion.config", "companion.link.modes"}


def test_sim_imports_of_the_companion_are_the_wire_and_the_world_only():
    used_exceptions = set()
    offending = []
    files = sorted(SIM.rglob("*.py"))
    assert len(files) > 50  # the walk really sees the stand-in
    for path in files:
        rel = path.relative_to(REPO).as_posix()
        for module in sorted(companion_imports(path.read_text())):
            if module in ALLOWED:
                continue
            excuse = _excused(rel, module)
            if excuse is None:
                offending.append(f"{rel}: {module}")
            else:
                used_exceptions.add(excuse)
    assert not offending, ("the stand-in imports companion internals (give it its own "
                           "model, or list the exception with its reason): " + "; ".join(offending))
    stale = set(EXCEPTIONS) - used_exceptions
    assert not stale, f"listed exceptions that no longer occur: {sorted(stale)}"


def test_the_simulated_world_never_imports_the_companion_core():
    """The physics, flight control, autopilot and camera: no exception at all."""
    for folder in ("physics", "flight", "autopilot", "camera", "mavlink_io"):
        for path in sorted((SIM / folder).rglob("*.py")):
            core = {m for m in companion_imports(path.read_text())
                    if _within(m, "companion.core") or _within(m, "companion.vision")}
            assert not core, f"{path.relative_to(REPO)} imports {sorted(core)}"
