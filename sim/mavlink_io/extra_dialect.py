"""Messages newer than pymavlink 2.4.50's bundled XML, generated with pymavlink's own mavgen.

pymavlink 2.4.50 lacks PROTOCOL_VERSION (300), which QGroundControl 4.x requests: without
an answer it falls back to MAVLink 1 for the vehicle (docs/WIRE.md §2.4, §6.6, §7.3). The message
is defined in `ibvs_extra.xml` beside this file (field layout of mavlink/common.xml; its CRC
extra, 217, is computed by mavgen). The Python module is generated once into a cache
directory (`$IBVS_CACHE_DIR`, default `~/.cache/ibvs`) and imported from there; its classes
pack with any pymavlink MAVLink object, so the stand-in's links (sequence, signing) are used.
If generation is impossible, `load()` returns None and the stand-in answers DENIED.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import tempfile
from pathlib import Path
from types import ModuleType

import pymavlink

_XML = Path(__file__).with_name("ibvs_extra.xml")
_cached: ModuleType | None = None
_failed = False


def _cache_dir() -> Path:
    base = os.environ.get("IBVS_CACHE_DIR") or str(Path.home() / ".cache" / "ibvs")
    return Path(base) / "mavlink"


def load() -> ModuleType | None:
    """The generated extra dialect module (cached), or None if it cannot be generated."""
    global _cached, _failed
    if _cached is not None or _failed:
        return _cached
    try:
        digest = hashlib.sha256(_XML.read_bytes() + pymavlink.__file__.encode()).hexdigest()
        target = _cache_dir() / f"ibvs_extra_{digest[:16]}.py"
        if not target.exists():
            _generate(target)
        spec = importlib.util.spec_from_file_location("ibvs_extra_dialect", target)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        _cached = module
    except Exception:  # noqa: BLE001 - optional: without it PROTOCOL_VERSION is DENIED
        _failed = True
    return _cached


def _generate(target: Path) -> None:
    import contextlib
    import io

    from pymavlink.generator import mavgen

    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        out = Path(tmp) / "ibvs_extra.py"
        opts = mavgen.Opts(str(out), wire_protocol="2.0", language="Python3", validate=False)
        with contextlib.redirect_stdout(io.StringIO()):  # mavgen prints its progress
            ok = mavgen.mavgen(opts, [str(_XML)])
        if not ok or not out.exists():
            raise RuntimeError("mavgen failed on ibvs_extra.xml")
        os.replace(out, target)  # atomic: concurrent stand-ins never see a partial file


def protocol_version_message():
    """PROTOCOL_VERSION as PX4 sends it: version 200, min 100, max 200, hashes zero."""
    module = load()
    if module is None:
        return None
    return module.MAVLink_protocol_version_message(200, 100, 200, [0] * 8, [0] * 8)
