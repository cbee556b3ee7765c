"""A bounded fuzz campaign over every target (about a minute in all): coverage-guided with
atheris in a subprocess per target when atheris is installed, else hypothesis in process.
Any crash, hang (5 s per input) or allocation over 2 GiB fails the test and leaves the input
in the test's temporary folder. `make fuzz` runs the long campaign."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.fuzz.targets import TARGETS, seeds

REPO = Path(__file__).resolve().parents[2]
SECONDS_PER_TARGET = int(os.environ.get("IBVS_FUZZ_SECONDS", "5"))
HAVE_ATHERIS = importlib.util.find_spec("atheris") is not None

pytestmark = [pytest.mark.slow, pytest.mark.timeout(SECONDS_PER_TARGET * 4 + 60)]


@pytest.mark.skipif(not HAVE_ATHERIS, reason="atheris not installed: the hypothesis run covers")
@pytest.mark.parametrize("name", list(TARGETS))
def test_atheris_campaign_finds_nothing(name, tmp_path):
    cmd = [sys.executable, "-m", "tests.fuzz.run", name,
           f"-max_total_time={SECONDS_PER_TARGET}", "-timeout=5", "-rss_limit_mb=2048",
           f"-artifact_prefix={tmp_path}/", "-print_final_stats=1"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True,
                          timeout=SECONDS_PER_TARGET * 4 + 30,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    runs = re.search(r"Done (\d+) runs", proc.stderr)
    print(f"{name}: {runs.group(1) if runs else '?'} executions in {SECONDS_PER_TARGET} s")
    assert proc.returncode == 0, (f"the fuzzer found a failure in {name}; input in {tmp_path}\n"
                                  + proc.stderr[-4000:])
    assert runs is not None and int(runs.group(1)) > 0, proc.stderr[-2000:]


@pytest.mark.parametrize("name", list(TARGETS))
def test_hypothesis_campaign_finds_nothing(name):
    """Random and seed-derived inputs in process (also where atheris cannot be installed)."""
    target = TARGETS[name]
    for seed in seeds(name):
        target(seed)

    def mutate(seed: bytes, cut: int, junk: bytes) -> bytes:
        cut %= len(seed) + 1
        return seed[:cut] + junk + seed[cut + len(junk):]

    corpus = st.binary(max_size=512) | st.builds(
        mutate, st.sampled_from(seeds(name)), st.integers(0, 1 << 16), st.binary(max_size=16))

    @settings(max_examples=60 if HAVE_ATHERIS else 400, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(data=corpus)
    def run(data: bytes) -> None:
        target(data)

    run()
