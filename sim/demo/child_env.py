"""The environment of the `python -m companion.cli ...` children the demo starts.

The children run in the flight's output folder, not in a source tree (an installed wheel has
none), so they must be told where this process imported `companion` from: otherwise a
checkout run without installing would not find it, and a worktree next to an editable install
would start the other tree's code.
"""

from __future__ import annotations

import os
import site
from collections.abc import Mapping
from pathlib import Path

import companion


def import_root() -> Path:
    """The folder that holds the `companion` package this process runs."""
    return Path(companion.__file__).resolve().parents[1]


def companion_cli_env(base: Mapping[str, str]) -> dict[str, str]:
    """`base` with PYTHONPATH led by `import_root()`, unless that is a site-packages folder
    (the child finds it anyway; put first it would shadow the standard library)."""
    root = str(import_root())
    site_dirs = {str(Path(p).resolve()) for p in (*site.getsitepackages(), site.getusersitepackages())}
    if root in site_dirs:
        return dict(base)
    rest = [p for p in base.get("PYTHONPATH", "").split(os.pathsep) if p and p != root]
    return {**base, "PYTHONPATH": os.pathsep.join([root, *rest])}
