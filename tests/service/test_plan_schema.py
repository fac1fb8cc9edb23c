"""The plan document's schema (service.schemas.plan): it follows the certificate's dataclasses,
round-trips every plan the pipeline writes unchanged, and refuses a bad file naming the field."""

from __future__ import annotations

import copy
import dataclasses
import json
import types
import typing
from typing import Any

import pytest
from pydantic import BaseModel

from firmware_sim.motion_map import MotionMap
from service.certificate import Certificate, PhaseFigures, Violation
from service.errors import PlanFileError
from service.pipeline import (
    load_plan_document,
    plan_document_of,
    plan_scenario,
    plan_to_document,
)
from service.schemas.plan import (
    CertificateDoc,
    MotionMapDoc,
    PhaseFiguresDoc,
    PlanDocument,
    ViolationDoc,
    parse_plan_document,
)
from tests.service.scenarios import example, small_2d


@pytest.fixture(scope="module")
def plans() -> dict[str, dict[str, Any]]:
    """The JSON forms of a 2-D, a 3-D and a searched plan (as ``fleet plan -o`` writes them)."""
    auto = small_2d()
    del auto["route"]
    return {
        "2d": plan_to_document(plan_scenario(example("paper_case_study"))),
        "3d": plan_to_document(plan_scenario(example("quadcopter_gap_3d"))),
        "auto": plan_to_document(plan_scenario(auto)),
    }


def _wire_type(tp: Any, models: dict[Any, type[BaseModel]]) -> Any:
    """The model's type of a dataclass field: floats may be null (infinities cleaned to None),
    nested dataclasses become their models."""
    origin = typing.get_origin(tp)
    if tp is float:
        return float | None
    if origin in (types.UnionType, typing.Union):
        args = [_wire_type(a, models) for a in typing.get_args(tp)]
        out = args[0]
        for a in args[1:]:
            out = out | a
        return out
    if origin is list:
        (inner,) = typing.get_args(tp)
        return list[models.get(inner, inner)]  # type: ignore[misc]
    return models.get(tp, tp)


@pytest.mark.parametrize(
    ("dataclass", "model"),
    [(Certificate, CertificateDoc), (PhaseFigures, PhaseFiguresDoc), (Violation, ViolationDoc)],
)
def test_certificate_models_follow_the_certificate_dataclasses(
    dataclass: type, model: type[BaseModel]
) -> None:
    models = {PhaseFigures: PhaseFiguresDoc, Violation: ViolationDoc}
    hints = typing.get_type_hints(dataclass)
    fields = [f.name for f in dataclasses.fields(dataclass)]
    assert list(model.model_fields) == fields, "add or remove the same fields in the model"
    for name in fields:
        want = _wire_type(hints[name], models)
        got = model.model_fields[name].annotation
        if name == "status":  # the model names the two statuses
            assert got == typing.Literal["violated", "unproven"]
            continue
        assert got == want, f"{model.__name__}.{name}: {got} but the dataclass says {want}"


@pytest.mark.parametrize("kind", ["2d", "3d", "auto"])
def test_every_plan_the_pipeline_writes_round_trips_unchanged(
    plans: dict[str, dict[str, Any]], kind: str
) -> None:
    doc = plans[kind]
    model = parse_plan_document(json.loads(json.dumps(doc)))
    assert model.to_json_dict() == doc
    assert json.loads(model.to_json()) == doc
    assert (model.route_planner is not None) == (kind == "auto") == ("route_planner" in doc)
    for ph in doc["phases"]:  # the keys of the other dimension are absent, not null
        assert ("peak_force_N" in ph) == (kind != "3d")
        assert ("peak_thrust_N" in ph) == ("max_tilt_deg" in ph) == (kind == "3d")


def test_null_figures_stay_null_and_absent_scenario_keys_stay_absent(
    plans: dict[str, dict[str, Any]],
) -> None:
    doc = plans["2d"]
    assert doc["certificate"]["max_thrust_N"] is None
    assert "z_range" not in doc["scenario"]["domain"]  # 2-D: omitted, not null
    again = parse_plan_document(doc).to_json_dict()
    assert again["certificate"]["max_thrust_N"] is None
    assert again["scenario"]["domain"] == doc["scenario"]["domain"]


def test_the_map_document_is_the_motion_maps_wire_dictionary(
    plans: dict[str, dict[str, Any]],
) -> None:
    for doc in plans.values():
        m = MotionMap.from_dict(doc["motion_map"])
        assert MotionMapDoc.model_validate(m.to_dict()).to_wire() == m.to_dict()
        assert load_plan_document(doc).motion_map == m


def test_the_conversion_gives_the_model_and_its_json_form() -> None:
    p = plan_scenario(small_2d())
    model = plan_document_of(p)
    assert isinstance(model, PlanDocument)
    assert model.to_json_dict() == plan_to_document(p)
    assert model.agents.count == 4 and model.dim == 2
    assert model.certificate.ok and model.certificate.min_det_Q == p.certificate.min_det_Q


def _edited(doc: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    out = copy.deepcopy(doc)
    node: Any = out
    keys = [int(k) if k.isdigit() else k for k in path.split(".")]
    for k in keys[:-1]:
        node = node[k]
    if value is KeyError:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return out


@pytest.mark.parametrize(
    ("path", "value", "field", "message"),
    [
        ("certificate.min_det_Q", "0.5", "certificate.min_det_Q", "number"),
        ("certificate.ok", 1, "certificate.ok", "boolean"),
        ("agents.count", KeyError, "agents.count", "required"),
        ("phases.0.timing", "fast", "phases[0].timing", "'given', 'minimum' or 'blended'"),
        ("motion_map.phases.1.from.scale", [1.0, True], "motion_map.phases[1].from.scale[1]", ""),
        ("certificate.surprise", 1, "certificate.surprise", "unknown key"),
        ("scenario.agents.mass_kg", -1.0, "scenario.agents.mass_kg", "greater than"),
        ("version", 2, "version", "1"),
    ],
)
def test_a_bad_plan_file_is_refused_naming_the_field(
    plans: dict[str, dict[str, Any]], path: str, value: Any, field: str, message: str
) -> None:
    with pytest.raises(PlanFileError) as e:
        load_plan_document(_edited(plans["2d"], path, value))
    assert [r.field for r in e.value.reasons] == [field]
    assert message in e.value.reasons[0].message


def test_a_scenario_file_given_as_a_plan_is_refused_by_its_format() -> None:
    with pytest.raises(PlanFileError) as e:
        parse_plan_document(small_2d())
    assert [r.field for r in e.value.reasons] == ["format"]
    assert "fleet plan" in (e.value.reasons[0].fix or "")
    with pytest.raises(PlanFileError, match="JSON object"):
        parse_plan_document([1, 2])
