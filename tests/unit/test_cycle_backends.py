"""The compiled step (planner._cycle) against the Python reference (planner.cycle.PythonCycle):
the same random inputs of every kind (tests/cycle_inputs.py) — each obstacle kind, the other arm,
near singularities, at joint limits, the QP inactive, active and infeasible, the hand, the
retreat — give the same answer: the command within 1e-9 rad/s, every other term with it."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from planner.cycle import PLACE, CompiledCycle, CycleInput, PythonCycle
from tests.cycle_inputs import CASES, descriptions, random_input

TOLERANCE = 1e-9


@pytest.fixture(scope="module")
def steps() -> dict[str, tuple[PythonCycle, CompiledCycle]]:
    return {name: (PythonCycle(d), CompiledCycle(d)) for name, d in descriptions().items()}


def placer(step: PythonCycle):
    def place(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = step.step(CycleInput(PLACE, q, np.zeros(6), 0, 0.002, 0.1, 0.002, np.zeros(6), 0.0))
        return out.parts, out.tcp
    return place


def assert_same(reference, compiled, inp: CycleInput) -> None:
    context = f"phase {inp.phase}, {len(inp.obstacles)} obstacles, {len(inp.others)} parts of the other arm"
    assert compiled.qp_status == reference.qp_status, context
    assert compiled.qp_ok == reference.qp_ok and compiled.rows == reference.rows, context
    np.testing.assert_allclose(compiled.qd, reference.qd, rtol=0, atol=TOLERANCE, err_msg=context)
    for name in ("v_a", "v_r", "v_e", "omega", "lower", "upper", "parts", "part_velocities", "tcp", "joints"):
        np.testing.assert_allclose(getattr(compiled, name), getattr(reference, name), rtol=0, atol=TOLERANCE,
                                   err_msg=f"{name}: {context}")
    for name in ("position_error", "angle_error", "min_distance", "hand_distance", "lost_gap"):
        a, b = getattr(compiled, name), getattr(reference, name)
        assert a == pytest.approx(b, abs=TOLERANCE) or (a == b), f"{name}: {a} vs {b}: {context}"
    assert compiled.reached == reference.reached and compiled.lost_obstacle == reference.lost_obstacle, context
    assert compiled.active_rows == reference.active_rows, context
    np.testing.assert_array_equal(compiled.turns, reference.turns, err_msg=context)
    np.testing.assert_array_equal(compiled.pair_part, reference.pair_part, err_msg=context)
    np.testing.assert_array_equal(compiled.pair_obstacle, reference.pair_obstacle, err_msg=context)
    np.testing.assert_allclose(compiled.pair_values, reference.pair_values, rtol=0, atol=TOLERANCE, err_msg=context)
    assert compiled.closest == reference.closest, context
    np.testing.assert_allclose(compiled.A, reference.A, rtol=0, atol=TOLERANCE, err_msg=context)
    np.testing.assert_allclose(compiled.b, reference.b, rtol=0, atol=TOLERANCE, err_msg=context)


@pytest.mark.parametrize("arm", ["ur10", "ur5"])
@pytest.mark.parametrize("case", CASES)
def test_the_compiled_step_is_the_reference(steps, arm: str, case: str) -> None:
    reference, compiled = steps[arm]
    rng = np.random.default_rng(zlib.crc32(f"{arm} {case}".encode()))
    for _ in range(60):
        inp = random_input(rng, reference.description, placer(reference), case)
        assert_same(reference.step(inp), compiled.step(inp), inp)


def test_every_outcome_of_the_step_is_met(steps) -> None:
    """The random inputs above reach every branch: free space, rows inactive, the QP solved, the
    acceleration limit relaxed, the QP infeasible, and the retreat and hold phases."""
    reference, compiled = steps["ur10"]
    rng = np.random.default_rng(7)
    seen: set[str] = set()
    for _ in range(600):
        inp = random_input(rng, reference.description, placer(reference))
        out = reference.step(inp)
        assert_same(out, compiled.step(inp), inp)
        seen.add(out.qp_status if out.qp_status else f"phase {inp.phase}")
    assert {"free space", "rows inactive", "solved", "solved, acceleration limit relaxed", "infeasible",
            "phase 0", "phase 1"} <= seen, seen


def test_a_daemon_without_its_compiled_step_says_how_to_build_it(monkeypatch) -> None:
    import planner.cycle
    from armm_server.config import load_config
    from armm_server.preflight import compiled_step_missing
    from tests.conftest import CONFIG

    config = load_config(CONFIG)
    assert config.planner.backend == "compiled" and compiled_step_missing(config) is None  # built here
    monkeypatch.setattr(planner.cycle, "compiled_available", lambda: "No module named 'planner._cycle'")
    said = compiled_step_missing(config)
    assert said is not None and "\n" not in said
    assert "planner._cycle" in said and "./scripts/run" in said and "planner.backend: python" in said
    python = config.model_copy(update={"planner": config.planner.model_copy(update={"backend": "python"})})
    assert compiled_step_missing(python) is None


def test_the_compiled_step_runs_coal_and_daqp_only() -> None:
    from pydantic import ValidationError

    from armm_server.config import PlannerConfig

    with pytest.raises(ValidationError, match="backend: python"):
        PlannerConfig(qp_solver="osqp")
    assert PlannerConfig(qp_solver="osqp", backend="python").backend == "python"
