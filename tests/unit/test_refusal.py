"""The refusal shape (armm_server/api/errors.py) without a running daemon: the body, the one
mapping of the services' exceptions, and pydantic's errors turned into sentences with a field."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from armm_server.api.errors import Refusal, refusal_from, refusal_from_validation, unprocessable
from armm_server.api.models import RegistrationBody, SimBodyBody, TargetBody
from armm_server.arm import CommandRefused
from armm_server.objects import ObjectError
from armm_server.services.catheter import CatheterRefused
from armm_server.services.registration import RegistrationRefused

SHAPE = {"detail", "field", "limit", "state", "holder"}


def test_the_body_has_detail_and_only_the_keys_that_are_known() -> None:
    assert Refusal(404, "unknown arm 'ur3'").body() == {"detail": "unknown arm 'ur3'"}
    body = Refusal(409, "ur10 is held by console-2", state="moving", holder="console-2").body()
    assert body == {"detail": "ur10 is held by console-2", "state": "moving", "holder": "console-2"}
    assert json.loads(json.dumps(body)) == body
    refusal = Refusal(422, "x_mm: 5 exceeds 3 mm", field="x_mm", limit=3, extra={"figures": {"rms_mm": 1}})
    assert refusal.status_code == 422 and refusal.body()["limit"] == 3 and refusal.body()["figures"] == {"rms_mm": 1}


@pytest.mark.parametrize(("args", "kwargs"), [
    ((200, "fine"), {}),
    ((409, ""), {}),
    ((409, "taken"), {"extra": {"detail": "another"}}),
])
def test_a_refusal_is_an_error_status_with_a_sentence(args, kwargs) -> None:
    with pytest.raises(ValueError):
        Refusal(*args, **kwargs)


def test_unprocessable_names_the_field_first_and_carries_the_limit() -> None:
    body = unprocessable("max_speed_mm_s", "900 exceeds the TCP speed limit 250 mm/s", limit=250).body()
    assert body == {"detail": "max_speed_mm_s: 900 exceeds the TCP speed limit 250 mm/s", "field": "max_speed_mm_s",
                    "limit": 250}


def test_the_services_refusals_map_to_one_shape() -> None:
    arm = refusal_from(CommandRefused("arm ur5 is in state estop (estop): target refused"), state="estop")
    assert (arm.status_code, arm.body()) == (409, {"detail": "arm ur5 is in state estop (estop): target refused",
                                                   "state": "estop"})
    limit = refusal_from(CatheterRefused(422, "angle_deg", "150° exceeds the largest tip angle 90°"))
    assert (limit.status_code, limit.body()) == (422, {"detail": "angle_deg: 150° exceeds the largest tip angle 90°",
                                                       "field": "angle_deg"})
    state = refusal_from(CatheterRefused(409, "state", "estop is latched: reset it first"))
    assert (state.status_code, state.body()) == (409, {"detail": "estop is latched: reset it first"})
    fit = refusal_from(RegistrationRefused("pairs", "RMS residual 3 mm exceeds the limit 1 mm", {"rms_mm": 3.0}),
                       extra={"T_O_G_in_force": [[1.0]]})
    assert fit.status_code == 422 and fit.body() == {
        "detail": "pairs: RMS residual 3 mm exceeds the limit 1 mm", "field": "pairs", "figures": {"rms_mm": 3.0},
        "T_O_G_in_force": [[1.0]]}
    run = refusal_from(RegistrationRefused("auto", "an automatic registration is already running"))
    assert run.status_code == 409 and run.body()["detail"] == "an automatic registration is already running"
    missing = refusal_from(ObjectError(404, "no tracked body 'NOPE' (tracked: none)"))
    assert (missing.status_code, missing.body()) == (404, {"detail": "no tracked body 'NOPE' (tracked: none)"})
    with pytest.raises(TypeError):
        refusal_from(RuntimeError("not a refusal"))


def test_what_a_service_attaches_to_its_refusal_is_carried_over() -> None:
    """A service can say more (the arms' owner, a limit) by setting attributes, with no change to the mapping."""
    refused = CommandRefused("arm ur10 is held by console-2")
    refused.holder = "console-2"  # type: ignore[attr-defined]
    refused.state = "moving"  # type: ignore[attr-defined]
    assert refusal_from(refused).body() == {"detail": "arm ur10 is held by console-2", "state": "moving",
                                            "holder": "console-2"}
    limited = CatheterRefused(422, "angle_deg", "150° exceeds the largest tip angle 90°")
    limited.limit = 90.0  # type: ignore[attr-defined]
    assert refusal_from(limited).body()["limit"] == 90.0


def _refusal(model, raw: bytes) -> dict:
    with pytest.raises(ValidationError) as caught:
        model.model_validate_json(raw)
    # FastAPI puts where the value came from first; the mapping drops it
    errors = [{**e, "loc": ("body", *e["loc"])} for e in caught.value.errors()]
    return refusal_from_validation(errors).body()


@pytest.mark.parametrize(("model", "raw", "field", "limit", "words"), [
    (TargetBody, b'{"position_mm": [1, 2, NaN], "rotvec_rad": [0, 0, 0]}', "position_mm", None,
     "position_mm[2]: Input should be a finite number"),
    (TargetBody, b'{"position_mm": [1, 2], "rotvec_rad": [0, 0, 0]}', "position_mm", 3,
     "position_mm: should have exactly 3 numbers, not 2"),
    (TargetBody, b'{"position_mm": [1, 2, 3, 4], "rotvec_rad": [0, 0, 0]}', "position_mm", 3, "exactly 3"),
    (TargetBody, b'{"position_mm": [1, 2, 3], "quat_wxyz": [1, 0, 0]}', "quat_wxyz", 4, "exactly 4"),
    (TargetBody, b'{"position_mm": [1, 2, 3], "quat_wxyz": [2, 0, 0, 0]}', "quat_wxyz", "1 ± 0.001",
     "quat_wxyz: must be a unit quaternion (norm 2.000000, allowed 1 ± 0.001)"),
    (TargetBody, b'{"position_mm": [1, 2, 3], "rotvec_rad": [0, 0, 0], "max_speed_mm_s": -1}', "max_speed_mm_s", 0,
     "max_speed_mm_s: Input should be greater than 0"),
    (TargetBody, b'{"position_mm": [1, 2, 3]}', None, None,
     "request body: give exactly one of rotvec_rad or quat_wxyz"),
    (RegistrationBody, b'{"pairs": [{"tracker_mm": [NaN, 0, 0], "global_mm": [0, 0, 0]}]}', "pairs.0.tracker_mm",
     None, "pairs.0.tracker_mm[0]: Input should be a finite number"),
    (RegistrationBody, b'{"pairs": []}', "pairs", 3, "pairs: List should have at least 3 items"),
    (SimBodyBody, b'{"name": "a b", "position_mm": [0, 0, 0]}', "name", "^[A-Za-z0-9_.\\-]+$", "name: String should"),
    (SimBodyBody, b'{"name": "b", "position_mm": [0, 0, 0], "motion": {"kind": "spin"}}', "motion.kind",
     "'static', 'sine' or 'path'", "motion.kind: Input should be"),
    (SimBodyBody, b'{"name": "b", "position_mm": [0, 0, 0], "motion": {"kind": "sine", "axis": [0, 0, 0]}}',
     "motion", None, "motion: axis must be a non-zero vector"),
])
def test_validation_errors_name_the_field_path_and_the_constraint(model, raw, field, limit, words) -> None:
    body = _refusal(model, raw)
    assert words in body["detail"]
    assert body.get("field") == field and body.get("limit") == limit
    assert set(body) - SHAPE == {"errors"} and body["errors"][0]["detail"] in body["detail"]


def test_every_problem_of_a_request_is_in_the_sentence_and_the_list() -> None:
    body = _refusal(TargetBody, b'{"position_mm": [NaN, 0, 0], "rotvec_rad": [0, 0, 0], "colour": "red"}')
    assert [e.get("field") for e in body["errors"]] == ["position_mm", "colour"]
    assert body["field"] == "position_mm" and "; colour: Extra inputs are not permitted" in body["detail"]


def test_a_body_that_is_not_json_is_refused_naming_the_body() -> None:
    body = refusal_from_validation([{"type": "json_invalid", "loc": ("body", 0), "msg": "JSON decode error",
                                     "ctx": {"error": "Expecting value"}}]).body()
    assert body["detail"] == "request body: JSON decode error (Expecting value) at character 0"
    assert body["field"] == "body" and "limit" not in body  # as a body that is not even text


def test_a_query_parameter_is_named_without_its_source() -> None:
    body = refusal_from_validation([{"type": "greater_than_equal", "loc": ("query", "since"),
                                     "msg": "Input should be greater than or equal to 0", "ctx": {"ge": 0}}]).body()
    assert body["detail"] == "since: Input should be greater than or equal to 0"
    assert body["field"] == "since" and body["limit"] == 0
