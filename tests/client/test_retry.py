"""lamp_client's retries against loopback servers that fail in each retried way (connection
refused, read timeout, connection closed with no answer, 502, 503 + Retry-After, 504, 429),
sync and async, each bounded in time; and what is not retried (a 4xx problem)."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest

from lamp_client import USER_AGENT, AsyncLampClient, LampApiError, LampClient, RetryPolicy, __version__
from lamp_client.retry import RetryBudget, RetryableStatus, retry_after_seconds

SITES = {"data": [{"site_id": "s", "simulated": True, "levels": []}]}
FAST = dict(wait_initial=0.01, wait_max=0.05, jitter=0.01)


class Script(BaseHTTPRequestHandler):
    """Answers the server's ``plan`` one step a request: an int status (problem body, with
    ``Retry-After: 0``), "close" (no answer), "sleep" (answers after 1 s) or "ok" (the sites list)."""

    def log_message(self, *a):
        pass

    def do_GET(self):
        srv = self.server
        srv.seen.append(dict(self.headers))
        step = srv.plan.pop(0) if srv.plan else "ok"
        if step == "close":
            self.close_connection = True
            return
        if step == "sleep":
            time.sleep(1.0)
            step = "ok"
        status = 200 if step == "ok" else int(step)
        body = json.dumps(SITES if status == 200 else {"status": status, "code": "NOT_READY",
                                                        "detail": "maps are loading"}).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        if status in (429, 503):
            self.send_header("Retry-After", srv.retry_after)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


@pytest.fixture
def server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), Script)
    srv.plan, srv.seen, srv.retry_after, srv.daemon_threads = [], [], "0", True
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    srv.url = f"http://127.0.0.1:{srv.server_address[1]}"
    yield srv
    srv.shutdown()
    srv.server_close()


@pytest.mark.parametrize("plan", [[502], [503], [504], [429], ["close"], [502, 503, 504]])
def test_retried_statuses_and_dropped_connections(server, plan):
    events = []
    server.plan = list(plan)
    t0 = time.monotonic()
    with LampClient(server.url, retry=RetryPolicy(attempts=4, **FAST), on_retry=events.append) as lamp:
        assert lamp.sites()[0].site_id == "s"
    assert time.monotonic() - t0 < 5
    assert [e.attempt for e in events] == list(range(1, len(plan) + 1))
    assert [e.reason for e in events] == [str(p) if isinstance(p, int) else "RemoteProtocolError" for p in plan]
    assert len(server.seen) == len(plan) + 1


def test_read_timeout_is_retried(server):
    server.plan = ["sleep"]
    events = []
    with LampClient(server.url, timeout=0.2, retry=RetryPolicy(attempts=2, **FAST), on_retry=events.append) as lamp:
        assert lamp.sites()[0].site_id == "s"
    assert [e.reason for e in events] == ["ReadTimeout"]


def test_connection_refused_gives_up_within_budget():
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    events = []
    t0 = time.monotonic()
    with LampClient(f"http://127.0.0.1:{port}", retry=RetryPolicy(attempts=3, **FAST), on_retry=events.append) as lamp:
        with pytest.raises(httpx.ConnectError):
            lamp.sites()
    assert time.monotonic() - t0 < 5
    assert [e.reason for e in events] == ["ConnectError", "ConnectError"]


def test_retry_after_is_honoured_capped_and_bounded_in_total_time(server):
    server.plan, server.retry_after = [503, 503], "1"
    events = []
    with LampClient(server.url, retry=RetryPolicy(attempts=5, max_retry_after=0.1, **FAST),
                    on_retry=events.append) as lamp:
        assert lamp.sites()
    assert [e.wait_s for e in events] == [0.1, 0.1]  # Retry-After: 1, capped at max_retry_after
    # Always 503, Retry-After 0.2 s, a budget of 0.5 s: the client gives up before the budget ends.
    server.plan, server.retry_after = [503] * 50, "1"
    t0 = time.monotonic()
    with LampClient(server.url, retry=RetryPolicy(attempts=50, total_s=0.5, max_retry_after=0.2, **FAST)) as lamp:
        with pytest.raises(LampApiError) as e:
            lamp.sites()
    assert e.value.status == 503 and e.value.code == "NOT_READY"
    assert time.monotonic() - t0 < 0.5 + 0.5  # the budget plus one request's time at most
    assert 2 <= 50 - len(server.plan) <= 4


def test_client_errors_are_not_retried_and_user_agent(server):
    server.plan = [404]
    with LampClient(server.url, retry=RetryPolicy(attempts=4, **FAST), api_key="k" * 16) as lamp:
        with pytest.raises(LampApiError) as e:
            lamp.sites()
    assert e.value.status == 404 and len(server.seen) == 1
    assert server.seen[0]["User-Agent"] == USER_AGENT and USER_AGENT.startswith(f"lamp-client/{__version__} ")
    assert server.seen[0]["Authorization"] == "Bearer " + "k" * 16


def test_async_client_retries_the_same_way(server):
    server.plan = [503, "close", 504]
    events = []

    async def go():
        async with AsyncLampClient(server.url, retry=RetryPolicy(attempts=4, **FAST), on_retry=events.append) as lamp:
            return await lamp.sites()

    t0 = time.monotonic()
    assert asyncio.run(go())[0].site_id == "s"
    assert time.monotonic() - t0 < 5
    assert [e.reason for e in events] == ["503", "RemoteProtocolError", "504"]
    assert server.seen[0]["User-Agent"] == USER_AGENT


def test_backoff_is_exponential_with_jitter_and_capped():
    import random

    now = [0.0]
    budget = RetryBudget(RetryPolicy(attempts=10, total_s=100, wait_initial=0.5, wait_max=3.0, jitter=0.25),
                         "GET", "/x", clock=lambda: now[0], rng=random.Random(1))
    resp = httpx.Response(502, request=httpx.Request("GET", "http://h/x"))
    waits = [budget(RetryableStatus(resp)) for _ in range(5)]
    bases = [0.5, 1.0, 2.0, 3.0, 3.0]
    assert all(b <= w <= b + 0.25 for w, b in zip(waits, bases)) and len(set(w - b for w, b in zip(waits, bases))) > 1
    assert budget(ValueError("not retried")) is False
    now[0] = 99.0  # the next wait would end past total_s
    assert budget(RetryableStatus(resp)) is False


def test_retry_after_forms():
    assert retry_after_seconds("5") == 5.0
    assert retry_after_seconds("Wed, 21 Oct 2015 07:28:00 GMT", now=1445412470.0) == 10.0
    assert retry_after_seconds(None) is None and retry_after_seconds("soon") is None


def test_api_key_is_sent_on_every_try_and_a_401_is_not_retried(server):
    server.plan = [429, "ok", 401]
    key = "read-key-0123456789abcdef"
    with LampClient(server.url, api_key=key, retry=RetryPolicy(attempts=3, **FAST)) as c:
        assert c.sites()[0].site_id == "s"  # after one 429
        with pytest.raises(LampApiError) as e:
            c.sites()
    assert e.value.status == 401
    assert [h.get("Authorization") for h in server.seen] == [f"Bearer {key}"] * 3  # the 401 was tried once
    with LampClient(server.url, retry=RetryPolicy(attempts=1, **FAST)) as c:
        c.sites()
    assert "Authorization" not in server.seen[-1]  # no key: no header (a service without read keys)
