"""Spec YAML: round trips byte for byte; every malformed input names the file and the key."""

from __future__ import annotations

import pytest
from hypothesis import given, settings, strategies as st

from firmware_sim.world.spec import SpecError, dump_spec, load_spec, parse_spec, save_spec, spec_from_dict, template


@pytest.mark.parametrize("species", ["massoniana", "millet"])
def test_template_round_trips_byte_identical(tmp_path, species):
    spec = template(species, seed=42)
    path = tmp_path / "s.yaml"
    save_spec(path, spec)
    again = load_spec(path)
    assert again == spec
    assert dump_spec(again) == path.read_text()


@pytest.mark.parametrize("text, key", [
    ("stem: {height_mmm: 3}", "stem.height_mmm"),
    ("colour: red", "colour"),
    ("pot: {labels: [{width_mm: 20}, {azimuth: 3}]}", "pot.labels[1].azimuth"),
    ("needles: {fascicles: 10, bogus: 1}", "needles.bogus"),
])
def test_unknown_key_names_file_and_key(tmp_path, text, key):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(SpecError) as e:
        load_spec(path)
    assert str(path) in str(e.value)
    assert f"unknown key '{key}'" in str(e.value)


@pytest.mark.parametrize("text, key, what", [
    ("stem: {height_mm: tall}", "stem.height_mm", "number"),
    ("stem: {sides: 12.5}", "stem.sides", "integer"),
    ("pot: {labels: [{width_mm: 20}, {width_mm: true}]}", "pot.labels[1].width_mm", "number"),
    ("pot: {colour: [1, 2]}", "pot.colour", "3 numbers"),
    ("pot: {labels: 3}", "pot.labels", "list"),
    ("species: 7", "species", "massoniana"),
    ("stem: 5", "stem", "mapping"),
    ("seed: -1", "seed", "outside"),
    ("stem: {height_mm: .nan}", "stem.height_mm", "finite"),
    ("stem: {ground_diameter_mm: 3, top_diameter_mm: 4}", "stem.top_diameter_mm", "tapers"),
    ("pot: {height_mm: 50, soil_depth_mm: 60}", "pot.soil_depth_mm", "below"),
    ("needles: {angle_deg: 170}", "needles.angle_deg", "outside"),
])
def test_wrong_values_name_the_key(text, key, what):
    with pytest.raises(SpecError) as e:
        parse_spec(text, "f.yaml")
    msg = str(e.value)
    assert msg.startswith("f.yaml: ")
    assert key in msg and what in msg


def test_partial_spec_takes_species_template():
    s = parse_spec("species: millet\nstem: {height_mm: 52}\nleaves: {count: 3}")
    assert s.stem.height_mm == 52.0
    assert s.stem.ground_diameter_mm == template("millet").stem.ground_diameter_mm
    assert s.leaves.count == 3 and s.needles is None


def test_needs_foliage():
    with pytest.raises(SpecError, match="needles' or 'leaves'"):
        spec_from_dict({"species": "millet", "leaves": None})


def test_unreadable_file_is_a_spec_error(tmp_path):
    p = tmp_path / "x.yaml"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(SpecError, match=str(p)):
        load_spec(p)
    with pytest.raises(SpecError, match="cannot read"):
        load_spec(tmp_path / "missing.yaml")


@settings(max_examples=60, deadline=None)
@given(st.text(max_size=80))
def test_garbage_text_only_ever_raises_spec_error(text):
    try:
        parse_spec(text, "g.yaml")
    except SpecError as e:
        assert str(e).startswith("g.yaml")


def test_docs_reference_is_current():
    import dataclasses
    from pathlib import Path

    from firmware_sim.world import spec as spec_mod

    doc = (Path(__file__).parents[3] / "docs" / "seedling-spec.md").read_text()
    assert spec_mod.schema_markdown() in doc
    for cls in (spec_mod.SeedlingSpec, spec_mod.PotSpec, spec_mod.PotLabelSpec, spec_mod.StemSpec,
                spec_mod.NeedleSpec, spec_mod.BranchSpec, spec_mod.LeafSpec, spec_mod.SwaySpec):
        for f in dataclasses.fields(cls):
            assert f"`{f.name}`" in doc, f.name
