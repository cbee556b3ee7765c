"""`ibvs sweep`'s study variants (grid axes, study files, what each variant flies) and its
streamed records (resume, torn lines, a different campaign refused): pure or on files only,
no flight."""

from __future__ import annotations

import argparse
import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim.sweep.records import (
    CampaignMismatch,
    RecordWriter,
    flown,
    open_campaign,
    read_records,
)
from sim.sweep.study import Variant, expand, parse_axis, read_study, set_keys


def test_grid_axes_expand_to_every_combination_named_by_their_settings():
    axes = [parse_axis("gains.k=0.6,0.9"), parse_axis("latency=40,40-80"),
            parse_axis("wind=1,0,0;0,1,0")]
    assert axes[0] == ("gains.k", [0.6, 0.9])  # a config key's values are TOML values
    assert axes[1] == ("latency", ["40", "40-80"])  # a knob's are its option's text
    assert axes[2] == ("wind", ["1,0,0", "0,1,0"])  # a value with commas: ';' between
    variants = expand([], axes)
    assert len(variants) == 8
    assert variants[0] == Variant("gains.k=0.6 latency=40 wind=1,0,0",
                                  {"gains.k": 0.6, "latency": "40", "wind": "1,0,0"})
    assert variants[0].knobs() == {"latency": "40", "wind": "1,0,0"}
    assert variants[0].config_keys() == {"gains.k": 0.6}
    assert len({v.name for v in variants}) == 8
    assert expand([], []) == [Variant()]  # no study: the campaign's own settings


@given(st.lists(st.integers(1, 4), min_size=1, max_size=3))
def test_the_variants_are_the_product_of_the_axes(sizes):
    axes = [(f"t.k{i}", list(range(n))) for i, n in enumerate(sizes)]
    variants = expand([], axes)
    count = 1
    for n in sizes:
        count *= n
    assert len(variants) == count
    assert len({tuple(v.settings.items()) for v in variants}) == count


def test_a_study_file_lists_variants_times_its_grid(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text('[[variant]]\nname = "paper"\ngains = "paper"\n\n'
                    '[[variant]]\n"gains.k" = 1.2\nlatency = "40-80"\n\n'
                    '[grid.estimator]\nlambda = [0.05, 0.1]\n')
    variants = expand(*read_study(path))
    assert [v.name for v in variants] == [
        "paper estimator.lambda=0.05", "paper estimator.lambda=0.1",
        "gains.k=1.2 latency=40-80 estimator.lambda=0.05",
        "gains.k=1.2 latency=40-80 estimator.lambda=0.1"]
    assert variants[0].profile() == "paper"
    assert variants[3].settings == {"gains.k": 1.2, "latency": "40-80",
                                    "estimator.lambda": 0.1}


@pytest.mark.parametrize("text, message", [
    ('[variants]\nx = 1\n', "unknown tables variants"),
    ('[[variant]]\n[variant.gains]\nk = 1\n', 'write gains\'s keys as quoted dotted keys'),
    ('[grid]\n"gains.k" = []\n', "must be a non-empty list"),
    ('[grid]\nspeed = [1]\n', "'speed' is neither 'gains', a knob"),
    ('[[variant]]\nname = "a"\n[[variant]]\nname = "a"\n', "the same name"),
    ('grid = [', "not valid TOML"),
])
def test_bad_study_files_say_what_is_wrong(tmp_path, text, message):
    path = tmp_path / "study.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        expand(*read_study(path))


def test_set_keys_sets_dotted_keys_in_a_copy():
    base = {"gains": {"k": 0.9, "c": 3.0}, "limits": {"max_tilt_deg": 20.0}}
    out = set_keys(base, {"gains.k": 1.2, "approach.enabled": False})
    assert out == {"gains": {"k": 1.2, "c": 3.0}, "limits": {"max_tilt_deg": 20.0},
                   "approach": {"enabled": False}}
    assert base["gains"]["k"] == 0.9
    with pytest.raises(ValueError, match="gains.k.x: k is a value"):
        set_keys(base, {"gains.k.x": 1})


def _args(**knobs) -> argparse.Namespace:
    from sim.sweep.knobs import KNOB_OPTIONS

    values = {option[2:].replace("-", "_"): None for option, _, _ in KNOB_OPTIONS}
    return argparse.Namespace(gains="tuned", dialect="px4", **{**values, **knobs})


def test_variants_resolve_to_their_own_gains_knobs_and_ranges():
    from sim.sweep.variants import resolve

    plans = resolve(expand([], [parse_axis("gains.k=0.6,1.2"), parse_axis("latency=60")]),
                    _args(gusts="0.1"))
    assert [p.folder for p in plans] == ["v01-gains.k=0.6_latency=60",
                                         "v02-gains.k=1.2_latency=60"]
    assert plans[1].gains_tables["gains"]["k"] == 1.2
    assert plans[1].gains_tables["gains"]["c"] == 3.0  # the rest of the profile stays
    assert plans[1].ranges.latency_ms == (60.0, 60.0)
    assert plans[1].ranges.gust_std_m_s == (0.1, 0.1)  # the campaign's own knob too
    assert plans[1].knobs == "--latency 60 --gusts 0.1"
    (single,) = resolve(expand([], []), _args())
    assert single.folder == "" and single.gains_tables is None


@pytest.mark.parametrize("axis, message", [
    ("gains.kk=1", "gains.kk: unknown key"),  # the config's own errors name the key
    ("gains.k=-1", "gains.k: Input should be greater than 0"),
    ("gains.k=50", "gains.k = 50 is outside the safe envelope"),
    ("estimator.dhat0_m=3", "estimator.dhat0_m: set by the flight or its scenario"),
    ("latency=fast", "--latency: expected a number or a range"),
])
def test_a_variant_the_programs_would_refuse_is_refused_before_flying(axis, message):
    from sim.sweep.variants import resolve

    with pytest.raises(ValueError, match=message):
        resolve(expand([], [parse_axis(axis)]), _args())


SPEC = {"dialect": "px4", "gains": "tuned", "knobs": "", "variants": [{"name": ""}]}


def test_records_stream_and_resume(tmp_path):
    assert open_campaign(tmp_path, SPEC, resume=False) == []
    with RecordWriter(tmp_path) as writer:
        for seed in (3, 1):
            writer.write({"variant": "", "seed": seed, "success": True})
    # resumed: the records come back; a flight recorded twice counts once, the last
    with RecordWriter(tmp_path) as writer:
        writer.write({"variant": "", "seed": 3, "success": False})
    records = open_campaign(tmp_path, SPEC, resume=True)
    assert sorted((r["seed"], r["success"]) for r in records) == [(1, True), (3, False)]
    assert flown(records) == {("", 1), ("", 3)}
    # a flight stopped by Ctrl-C has no result: a resumed campaign flies it again
    assert flown([*records, {"variant": "v", "seed": 2, "failure": "interrupted"}]) == {
        ("", 1), ("", 3)}
    with pytest.raises(CampaignMismatch, match="already holds a campaign's records"):
        open_campaign(tmp_path, SPEC, resume=False)
    with pytest.raises(CampaignMismatch, match=r"another campaign \(gains differ\)"):
        open_campaign(tmp_path, {**SPEC, "gains": "paper"}, resume=True)


def test_a_torn_last_line_is_dropped_and_the_next_record_starts_clean(tmp_path):
    open_campaign(tmp_path, SPEC, resume=False)
    path = tmp_path / "records.jsonl"
    path.write_text(json.dumps({"seed": 0}) + "\n" + '{"seed": 1, "summ')  # killed mid-write
    assert [r["seed"] for r in read_records(path)] == [0]
    with RecordWriter(tmp_path) as writer:
        writer.write({"seed": 1})
    assert [r["seed"] for r in read_records(path)] == [0, 1]
    path.write_text('{"seed": 0}\nnot json\n')
    with pytest.raises(CampaignMismatch, match="line 2 is not a flight record"):
        read_records(path)


def test_the_time_left_follows_the_pace_so_far():
    from sim.sweep.progress import eta_s

    assert eta_s(0, 10, 5.0) is None
    assert eta_s(2, 10, 30.0) == pytest.approx(120.0)
    assert eta_s(10, 10, 30.0) == 0.0
