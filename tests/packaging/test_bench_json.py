"""`ibvs bench --json`: stdout is one JSON document, whatever the benches print meanwhile."""

from __future__ import annotations

import json

from companion import bench
from companion.cli import main


def chatty_bench() -> dict:
    """A bench that reports its progress on stdout, as several real ones do."""
    print("chatty: measuring ...")
    return {"median_us": 1.5}


def test_bench_json_parses_and_progress_goes_to_stderr(monkeypatch, capsys):
    monkeypatch.setattr(bench, "EXTRA_BENCHES",
                        [("chatty", __name__, "chatty_bench", ""),
                         ("absent", "no_such_module_for_bench", "bench", "")])
    assert main(["bench", "--json", "--repeats", "20"]) == 0
    captured = capsys.readouterr()
    figures = json.loads(captured.out)
    assert figures["chatty"] == {"median_us": 1.5}
    assert figures["absent"] == "not available in this build"
    assert figures["control_step_4_targets"]["n"] == 20
    assert "chatty: measuring" in captured.err


def test_bench_table_still_prints_the_progress_and_the_table(monkeypatch, capsys):
    monkeypatch.setattr(bench, "EXTRA_BENCHES", [("chatty", __name__, "chatty_bench", "")])
    assert main(["bench", "--repeats", "20"]) == 0
    out = capsys.readouterr().out
    assert "chatty: measuring" in out and "control_step_4_targets" in out
