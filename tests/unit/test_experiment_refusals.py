"""``armm-experiment``'s refusals, each from the daemon's answers (a stand-in for its client):
not ready, no scanner (2), a faulted coil drive or no simulated mockup (1), a needed body not
tracked, the lease held — each says why."""

from __future__ import annotations

import pytest

from experiments.cli import main, refusal
from experiments.client import ApiRefused


class Answers:
    """What the daemon would answer, route by route."""

    def __init__(self, ready: bool = True, scanner: bool = True, simulated: bool = True,
                 bodies: tuple[str, ...] = ("UR10", "UR5"), lease_holder: str | None = None,
                 fault: str | None = None, mockup: bool = True) -> None:
        self._ready, self.scanner, self.simulated = ready, scanner, simulated
        self.fault, self.mockup = fault, mockup
        self.bodies, self.lease_holder = bodies, lease_holder
        self.posted: list[str] = []

    def ready(self) -> tuple[bool, dict]:
        links = {"tracker": {"state": "connected" if self._ready else "lost"}}
        return self._ready, {"links": links}

    def get(self, path: str, **_: object) -> object:
        if path == "/api/v1/ultrasound" and not self.scanner:
            raise ApiRefused("GET", path, 404, {"detail": "no ultrasound scanner configured"})
        if path == "/api/v1/sim/bodies" and not self.simulated:
            raise ApiRefused("GET", path, 404, {"detail": "not simulated"})
        if path == "/api/v1/catheter":
            return {"fault": self.fault}
        if path == "/api/v1/sim/catheter" and not self.mockup:
            raise ApiRefused("GET", path, 404, {"detail": "no simulated catheter in a mockup"})
        if path == "/api/v1/world":
            return {"bodies": [{"name": n, "valid": True} for n in self.bodies]}
        return []

    def post(self, path: str, body: object = None) -> object:
        self.posted.append(path)
        if path == "/api/v1/control" and self.lease_holder:
            raise ApiRefused("POST", path, 409, {"detail": f"control is held by {self.lease_holder}"})
        return {}


@pytest.mark.parametrize(("answers", "words"), [
    (Answers(ready=False), "not ready (tracker lost)"),
    (Answers(scanner=False), "no ultrasound scanner"),
    (Answers(simulated=False), "not tracked: PHANTOM"),
    (Answers(bodies=("UR5",)), "not tracked: UR10"),
    (Answers(lease_holder="alice"), "held by alice"),
])
def test_each_refusal_says_why(answers: Answers, words: str) -> None:
    why, _ = refusal(answers, wait_ready_s=0.0)  # type: ignore[arg-type]
    assert why is not None and words in why


def test_a_daemon_that_can_run_it_is_not_refused_and_its_lease_is_taken() -> None:
    answers = Answers()
    assert refusal(answers, wait_ready_s=0.0) == (None, True)  # type: ignore[arg-type]
    assert answers.posted == ["/api/v1/control"]


@pytest.mark.parametrize(("answers", "words"), [
    (Answers(ready=False), "not ready (tracker lost)"),
    (Answers(fault="over_current"), "faulted: over_current"),
    (Answers(mockup=False), "no simulated catheter in a mockup"),
    (Answers(simulated=False), "not tracked: MOCKUP"),
    (Answers(bodies=("UR5",)), "not tracked: UR10"),
    (Answers(lease_holder="alice"), "held by alice"),
])
def test_each_refusal_of_experiment_1_says_why(answers: Answers, words: str) -> None:
    why, _ = refusal(answers, wait_ready_s=0.0, number=1)  # type: ignore[arg-type]
    assert why is not None and words in why


def test_experiment_1_needs_no_scanner() -> None:
    answers = Answers(scanner=False)
    assert refusal(answers, wait_ready_s=0.0, number=1) == (None, True)  # type: ignore[arg-type]
    assert answers.posted == ["/api/v1/control"]


def test_a_daemon_that_is_not_there_is_refused(capsys) -> None:
    assert main(["1", "--url", "http://127.0.0.1:9", "--token", "x"]) == 2
    assert "cannot start" in capsys.readouterr().err
