"""The atheris driver: `python -m tests.fuzz.run TARGET [libFuzzer options]`.

For example `python -m tests.fuzz.run frame_stream -max_total_time=60`. The seed corpus is
written to a fresh folder first (or pass a corpus folder of your own as the last argument);
crash inputs land in `-artifact_prefix` (default: the current folder). Exit status 0 means
the campaign found nothing.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import atheris

with atheris.instrument_imports(include=["companion", "sim"]):
    from tests.fuzz.targets import TARGETS, seeds


def main(argv: list[str]) -> None:
    if not argv or argv[0] not in TARGETS:
        print(f"usage: python -m tests.fuzz.run TARGET [libFuzzer options]; targets: "
              f"{', '.join(TARGETS)}", file=sys.stderr)
        raise SystemExit(2)
    name, options = argv[0], argv[1:]
    if not any(not o.startswith("-") for o in options):
        corpus = Path(tempfile.mkdtemp(prefix=f"ibvs-fuzz-{name}-"))
        for i, seed in enumerate(seeds(name)):
            (corpus / f"seed{i}").write_bytes(seed)
        options.append(str(corpus))
    target = TARGETS[name]
    atheris.Setup([sys.argv[0], *options], target)
    atheris.Fuzz()


if __name__ == "__main__":
    main(sys.argv[1:])
