"""core.params: one validated parameter tree (extra fields forbidden, bounds, schema)."""

from __future__ import annotations

import json
from typing import Any

import pytest
from pydantic import BaseModel, ValidationError

from scanclean.core.params import (
    DenoiseParams,
    LargeScaleParams,
    OutputParams,
    ResolvedParams,
    Scale,
    SmallScaleParams,
)


def _nested(path: str, value: Any) -> dict[str, Any]:
    section, name = path.split(".")
    return {section: {name: value}}


@pytest.mark.parametrize(
    ("tree", "where"),
    [
        ({"seed": 0}, "seed"),
        ({"large_scale": {"radius_fator": 2.0}}, "large_scale.radius_fator"),
        ({"small_scale": {"bandwidth": 1.0}}, "small_scale.bandwidth"),
        ({"output": {"colour": True}}, "output.colour"),
    ],
)
def test_unknown_fields_are_rejected_by_name(tree: dict[str, Any], where: str) -> None:
    with pytest.raises(ValidationError, match=rf"{where}\n  Extra inputs are not permitted"):
        DenoiseParams.model_validate(tree)


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        ("large_scale.radius", 0.0, "greater than 0"),
        ("large_scale.radius", -1.0, "greater than 0"),
        ("large_scale.radius_factor", 51.0, "less than or equal to 50"),
        ("large_scale.min_neighbors", 0, "greater than or equal to 1"),
        ("large_scale.clusters", 5, "less than or equal to 4"),
        ("large_scale.clusters", 0, "greater than or equal to 1"),
        ("large_scale.fuzziness", 1.0, "greater than 1"),
        ("large_scale.gamma", -0.5, "greater than or equal to 0"),
        ("large_scale.mapping", "medium", "'soft' or 'hard'"),
        ("large_scale.max_iterations", 0, "greater than or equal to 1"),
        # k = 3 left the residual test no surface anywhere: it deleted every point.
        ("small_scale.k", 3, "greater than or equal to 4"),
        ("small_scale.k_max", 3, "greater than or equal to 4"),
        ("small_scale.residual_k", 3, "greater than or equal to 4"),
        ("small_scale.k", 257, "less than or equal to 256"),
        ("small_scale.normal_bandwidth", 1e-300, "greater than or equal to 0.001"),
        ("small_scale.curvature_bandwidth", 1.5, "less than or equal to 1"),
        ("small_scale.kernel", "box", "'gaussian' or 'epanechnikov'"),
        ("small_scale.passes", 0, "greater than or equal to 1"),
        ("small_scale.passes", 6, "less than or equal to 5"),
        ("small_scale.sigma_offset", -1e-3, "greater than 0"),
        ("output.removed", "hide", "'drop' or 'keep'"),
        ("output.encoding", "binary", "'same', 'ascii'"),
        ("small_scale.k", "twelve", "valid integer"),
        ("small_scale.k", 12.5, "valid integer"),
    ],
)
def test_bounds_are_enforced_with_the_field_named(path: str, value: Any, message: str) -> None:
    with pytest.raises(ValidationError) as info:
        DenoiseParams.model_validate(_nested(path, value))
    errors = info.value.errors()
    assert len(errors) == 1
    assert ".".join(str(p) for p in errors[0]["loc"]) == path
    assert message in errors[0]["msg"]
    assert path in str(info.value)


@pytest.mark.parametrize(
    ("path", "value"),
    [
        ("large_scale.radius", 1e-9),
        ("large_scale.radius", 1e9),
        ("large_scale.clusters", 1),
        ("large_scale.clusters", 4),
        ("large_scale.gamma", 0.0),
        ("small_scale.k", 8),  # 4 with the residual test off (below)
        ("small_scale.k", 256),
        ("small_scale.passes", 5),
        ("output.encoding", "binary_big_endian"),
    ],
)
def test_values_at_the_bounds_are_accepted(path: str, value: Any) -> None:
    params = DenoiseParams.model_validate(_nested(path, value))
    section, name = path.split(".")
    assert getattr(getattr(params, section), name) == value


@pytest.mark.parametrize(("name", "value"), [("k", 4), ("k", 7), ("residual_k", 6)])
def test_a_k_too_small_for_the_residual_test_is_refused_unless_it_is_off(
    name: str, value: int
) -> None:
    # At k = 4 the residual test deleted 28-30 % of clean 5,000-point spheres and cubes.
    with pytest.raises(ValidationError) as info:
        DenoiseParams.model_validate({"small_scale": {name: value}})
    (error,) = info.value.errors()
    assert error["loc"] == ("small_scale", name)
    assert "residual_threshold: null" in error["msg"]
    off = DenoiseParams.model_validate(
        {"small_scale": {name: value}, "large_scale": {"residual_threshold": None}}
    )
    assert getattr(off.small_scale, name) == value
    no_stage_one = DenoiseParams.model_validate(
        {"small_scale": {name: value}, "large_scale": {"enabled": False}}
    )
    assert getattr(no_stage_one.small_scale, name) == value


def test_defaults_are_scale_free_and_complete() -> None:
    p = DenoiseParams()
    # Every absolute length is unset: it is derived from the cloud.
    assert p.large_scale.radius is None
    assert p.large_scale.min_neighbors is None
    assert p.small_scale.spatial_bandwidth is None
    assert p.small_scale.sigma_spatial is None
    assert p.small_scale.sigma_offset is None
    assert p.large_scale.enabled
    assert p.small_scale.enabled
    assert p.output.removed == "drop"
    assert p.output.encoding == "same"
    assert DenoiseParams.model_validate({}) == p


def test_paper_values() -> None:
    p = DenoiseParams.paper()
    assert p.small_scale.k == 12  # Sec. 3.2
    assert p.large_scale.min_neighbors == 6  # the experiment's `size`
    assert p.large_scale.mapping == "hard"
    assert p.large_scale.fuzziness == 2.0  # m of Eq. (1)
    assert p.large_scale.clusters == 2
    assert p.large_scale.noise_radius_factor == 0  # no noise-adaptive growth
    assert p.large_scale.residual_threshold is None  # no extra residual test
    assert p.small_scale.passes == 1
    assert p.small_scale.trilateral_order == 1  # Eq. (8): the weighted mean offset
    assert p != DenoiseParams()


def test_models_are_frozen() -> None:
    p = DenoiseParams()
    with pytest.raises(ValidationError, match="frozen"):
        p.small_scale.k = 5  # type: ignore[misc]


def test_json_round_trip() -> None:
    p = DenoiseParams.model_validate(
        {"large_scale": {"radius": 0.5, "mapping": "hard"}, "small_scale": {"k": 20}}
    )
    assert DenoiseParams.model_validate_json(p.model_dump_json()) == p
    resolved = ResolvedParams(
        large_scale=p.large_scale,
        small_scale=p.small_scale,
        output=p.output,
        scale=Scale(spacing=0.01, noise=0.002),
    )
    assert ResolvedParams.model_validate_json(resolved.model_dump_json()) == resolved
    # A resolved tree is a valid input tree once the measured scale is set aside.
    echoed = json.loads(resolved.model_dump_json(exclude={"scale"}))
    assert DenoiseParams.model_validate(echoed) == p


def _walk(schema: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """(model, field, property schema) for every field of every model in the schema."""
    models = {"DenoiseParams": schema, **schema.get("$defs", {})}
    return [
        (model, name, prop)
        for model, body in models.items()
        for name, prop in body.get("properties", {}).items()
    ]


def _ref_description(schema: dict[str, Any], prop: dict[str, Any]) -> str | None:
    ref = prop.get("$ref") or next(
        (a.get("$ref") for a in prop.get("allOf", []) if "$ref" in a), None
    )
    if ref is None:
        return None
    target: dict[str, Any] = schema["$defs"][ref.rsplit("/", 1)[-1]]
    return target.get("description")


def test_json_schema_describes_every_field() -> None:
    schema = DenoiseParams.model_json_schema()
    fields = _walk(schema)
    assert len(fields) >= 30
    missing = [
        f"{model}.{name}"
        for model, name, prop in fields
        if not (prop.get("description") or _ref_description(schema, prop))
    ]
    assert not missing, f"fields without a description: {missing}"


def test_json_schema_bounds_every_number() -> None:
    schema = DenoiseParams.model_json_schema()
    unbounded = []
    for model, name, prop in _walk(schema):
        options = prop.get("anyOf", [prop])
        for opt in options:
            if opt.get("type") in ("integer", "number") and not (
                "minimum" in opt or "exclusiveMinimum" in opt
            ):
                unbounded.append(f"{model}.{name}")
    assert not unbounded, f"numeric fields without a lower bound: {unbounded}"


@pytest.mark.parametrize("model", [LargeScaleParams, SmallScaleParams, OutputParams])
def test_every_section_forbids_extras_and_has_a_docstring(model: type[BaseModel]) -> None:
    assert model.model_config.get("extra") == "forbid"
    assert model.__doc__
    with pytest.raises(ValidationError, match="Extra inputs are not permitted"):
        model.model_validate({"nonsense": 1})


@pytest.mark.parametrize("text", ["Infinity", "-Infinity", "NaN", "1e400"])
def test_non_finite_numbers_are_refused_naming_the_field(text: str) -> None:
    with pytest.raises(ValidationError, match=r"large_scale\.radius") as info:
        DenoiseParams.model_validate_json(f'{{"large_scale": {{"radius": {text}}}}}')
    assert info.value.errors()[0]["type"] == "finite_number"


@pytest.mark.parametrize(
    "doc",
    [
        '{"large_scale": {"radius": true}}',  # lax mode read true as 1.0
        '{"large_scale": {"radius": "1.5"}}',  # and a numeric string as a number
        '{"small_scale": {"k": 12.5}}',
    ],
)
def test_json_values_of_the_wrong_type_are_refused(doc: str) -> None:
    with pytest.raises(ValidationError):
        DenoiseParams.model_validate_json(doc)


def test_normal_names_accept_a_json_array() -> None:
    names = DenoiseParams.model_validate_json('{"output": {"normal_names": ["a", "b", "c"]}}')
    assert names.output.normal_names == ("a", "b", "c")
