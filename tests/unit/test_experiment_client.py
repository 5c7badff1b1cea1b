"""The experiments' client feeding the catheter (experiments/client.py): a CID that stops short
(its servo lost for a moment: the daemon then holds it where it is) is sent the rest once, from
where it stopped, as the daemon's insert counts it; one that stops short twice is an error."""

from __future__ import annotations

import json

import httpx
import pytest

from experiments.client import Daemon


class StallingCid:
    """The daemon's /api/v1/catheter and /insert, with a CID that stops short ``stalls`` times."""

    def __init__(self, stalls: int) -> None:
        self.length = self.commanded = 0.0
        self.stalls = stalls
        self.inserts: list[float] = []

    def handle(self, request: httpx.Request) -> httpx.Response:
        if request.url.path == "/api/v1/catheter/insert":
            asked = json.loads(request.content)["length_mm"]
            base = self.length if abs(self.length - self.commanded) > 0.5 else self.commanded
            self.inserts.append(asked)
            self.commanded = base + asked
            if self.stalls:
                self.stalls -= 1
                self.length = base + 0.5 * asked  # half way, then the servo stopped answering
            else:
                self.length = self.commanded
            return httpx.Response(202, json={})
        return httpx.Response(200, json={"insertion_length_mm": self.length, "commanded_length_mm": self.commanded,
                                         "cid_moving": False})


class Clock:
    """The client's ``time``: sleeping moves it on at once."""

    def __init__(self) -> None:
        self.now = 0.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture(autouse=True)
def clock(monkeypatch: pytest.MonkeyPatch) -> Clock:
    fake = Clock()
    monkeypatch.setattr("experiments.client.time", fake)
    return fake


def client(cid: StallingCid) -> Daemon:
    daemon = Daemon("http://daemon", "token")
    daemon.http = httpx.Client(base_url="http://daemon", transport=httpx.MockTransport(cid.handle))
    return daemon


def test_a_cid_that_stopped_short_is_sent_the_rest_once() -> None:
    cid = StallingCid(stalls=1)
    client(cid).feed_to(40.0, 1e6)
    assert cid.inserts == [40.0, 20.0] and cid.length == pytest.approx(40.0)


def test_a_cid_that_stops_short_twice_is_an_error() -> None:
    cid = StallingCid(stalls=2)
    with pytest.raises(TimeoutError, match=r"did not reach 40\.0 mm"):
        client(cid).feed_to(40.0, 1e6)
    assert cid.inserts == [40.0, 20.0]


def test_a_length_already_commanded_is_waited_for_not_sent_again() -> None:
    cid = StallingCid(stalls=0)
    daemon = client(cid)
    daemon.start_feed(25.0, 10.0)
    daemon.feed_to(25.0, 10.0)
    assert cid.inserts == [25.0]
