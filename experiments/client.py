"""What an experiment asks of the daemon, over its public API (docs/api.md) and nothing else.

A thin synchronous client (httpx): the experiment is a script a lab runs beside the daemon, one
step after another, as a clinician's console would. Every refusal is an :class:`ApiRefused`
carrying the daemon's own words (its ``detail`` and ``field``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import httpx


class ApiRefused(Exception):
    def __init__(self, method: str, path: str, status: int, body: Any) -> None:
        detail = body.get("detail") if isinstance(body, dict) else body
        super().__init__(f"{method} {path}: {status} {detail}")
        self.status, self.detail, self.body = status, detail, body


class Daemon:
    def __init__(self, url: str, token: str, timeout_s: float = 30.0) -> None:
        self.http = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=timeout_s)

    def close(self) -> None:
        self.http.close()

    def call(self, method: str, path: str, **kwargs: Any) -> Any:
        answer = self.http.request(method, path, **kwargs)
        if answer.status_code >= 400:
            try:
                body = answer.json()
            except ValueError:
                body = answer.text
            raise ApiRefused(method, path, answer.status_code, body)
        kind = answer.headers.get("content-type", "")
        return answer.json() if kind.startswith("application/json") else answer.content

    def get(self, path: str, **kwargs: Any) -> Any:
        return self.call("GET", path, **kwargs)

    def post(self, path: str, body: Any = None) -> Any:
        return self.call("POST", path, json=body)

    def delete(self, path: str) -> Any:
        return self.call("DELETE", path)

    # ---- what experiments use --------------------------------------------------------------------

    def ready(self) -> tuple[bool, dict]:
        answer = self.http.get("/ready")
        body = answer.json()
        return answer.status_code == 200, body

    def arm(self, name: str) -> dict:
        return self.get(f"/api/v1/arms/{name}")

    def move(self, arm: str, position_mm: list[float], rotvec_rad: list[float], timeout_s: float = 30.0,
             should_stop: Callable[[], None] | None = None, retries: int = 1) -> dict:
        """Send a target and wait until the arm reached it; the arm's view then. An arm that
        stalls (no progress: the planner stuck beside an obstacle) is sent the target again
        ``retries`` times, as an operator would, before it is an error."""
        target = {"position_mm": list(map(float, position_mm)), "rotvec_rad": list(map(float, rotvec_rad))}
        for _attempt in range(retries + 1):
            self.post(f"/api/v1/arms/{arm}/target", target)
            view = self.wait_arm(arm, {"reached", "stalled"}, timeout_s, should_stop)
            if view["state"] == "reached":
                return view
        raise RuntimeError(f"{arm} stalled {retries + 1} times on its way to {target['position_mm']}: "
                           f"{view.get('reason')}")

    def wait_arm(self, arm: str, states: set[str], timeout_s: float,
                 should_stop: Callable[[], None] | None = None) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            view = self.arm(arm)
            if view["state"] in states:
                return view
            if view["state"] in ("fault", "estop", "stalled") and view["state"] not in states:
                raise RuntimeError(f"{arm} is {view['state']}: {view.get('reason')}")
            if should_stop is not None:
                should_stop()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{arm} not {'/'.join(sorted(states))} within {timeout_s:g} s "
                                   f"(it is {view['state']}: {view.get('reason')})")
            time.sleep(0.05)

    def insertion(self) -> tuple[float, float]:
        """The CID's inserted length and the length commanded (mm)."""
        status = self.get("/api/v1/catheter")
        return float(status["insertion_length_mm"]), float(status["commanded_length_mm"])

    def start_feed(self, length_mm: float, speed_mm_s: float) -> None:
        """Command the CID to ``length_mm`` inserted (from the length commanded), not waiting."""
        _, commanded = self.insertion()
        if abs(length_mm - commanded) >= 0.05:
            self.post("/api/v1/catheter/insert", {"length_mm": round(length_mm - commanded, 3),
                                                  "speed_mm_s": speed_mm_s})

    def feed_to(self, length_mm: float, speed_mm_s: float, should_stop: Callable[[], None] | None = None,
                retries: int = 1) -> None:
        """Feed (or retract) the catheter to ``length_mm`` and wait until it is there. A CID that
        stopped short (its servo lost for a moment: it then holds where it is) is sent the rest
        again ``retries`` times, as an operator would, before it is an error."""
        for _attempt in range(retries + 1):
            status = self.get("/api/v1/catheter")
            now, commanded = float(status["insertion_length_mm"]), float(status["commanded_length_mm"])
            if abs(now - length_mm) <= 0.2:
                return
            # what the daemon feeds from: the length commanded, or where a CID that stopped short is
            base = now if not status["cid_moving"] and abs(now - commanded) > 0.5 else commanded
            if abs(length_mm - base) >= 0.05:
                self.post("/api/v1/catheter/insert", {"length_mm": round(length_mm - base, 3),
                                                      "speed_mm_s": speed_mm_s})
            deadline = time.monotonic() + abs(length_mm - now) / speed_mm_s + 5.0
            while abs(self.insertion()[0] - length_mm) > 0.2 and time.monotonic() < deadline:
                if should_stop is not None:
                    should_stop()
                time.sleep(0.05)
        if abs(self.insertion()[0] - length_mm) > 0.2:
            raise TimeoutError(f"the CID did not reach {length_mm:.1f} mm")

    def wait_tracked(self, name: str, timeout_s: float = 10.0) -> None:
        """Until the tracker sees body ``name`` (RuntimeError after ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            bodies = {b["name"]: b for b in self.get("/api/v1/world")["bodies"]}
            if name in bodies and bodies[name]["valid"]:
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"tracked body {name} not seen within {timeout_s:g} s")
            time.sleep(0.05)

    def events_since(self, seq: int) -> tuple[list[dict], int]:
        """The events after ``seq``, and the sequence number to ask from next."""
        answer = self.get("/api/v1/events", params={"since": seq})
        return answer["events"], answer["last_seq"]
