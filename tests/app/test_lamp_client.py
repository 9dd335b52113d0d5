"""lamp_client against a live service (uvicorn on 127.0.0.1, the tiny demo site): query, sites,
to_nav2, the async client, errors, retries on 503 + Retry-After, and its models against the service's OpenAPI."""

from __future__ import annotations

import shutil
import socket
import threading
import time

import httpx
import pytest

from lamp_client import LampApiError, LampClient, pose_stamped_start, to_nav2


class FlakyFirst:
    """ASGI wrapper: the next ``n`` HTTP requests get 503 + ``Retry-After`` (as while maps load)."""

    def __init__(self, app, retry_after: str = "1"):
        self.app, self.n, self.retry_after, self.refused = app, 0, retry_after, 0

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and self.n > 0:
            self.n -= 1
            self.refused += 1
            await send({"type": "http.response.start", "status": 503,
                        "headers": [(b"content-type", b"application/problem+json"),
                                    (b"retry-after", self.retry_after.encode())]})
            await send({"type": "http.response.body", "body": b'{"status": 503, "code": "NOT_READY", '
                                                              b'"detail": "maps are still loading"}'})
            return
        await self.app(scope, receive, send)


@pytest.fixture(scope="module")
def live(tiny_cache, tmp_path_factory):
    """``(base_url, flaky, demo example)``: a real uvicorn server in a thread, bounded in time."""
    import uvicorn

    from app.main import create_app
    from app.settings import load_settings

    data = tmp_path_factory.mktemp("live")
    shutil.copytree(tiny_cache / "demo", data / "demo")  # the built tiny demo: imported, not rebuilt
    app = create_app(load_settings(data_dir=data, demo_preset="tiny", viewer=False, torch_threads=0))
    flaky = FlakyFirst(app)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(flaky, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                break
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    else:
        server.should_exit = True
        pytest.fail("the live test server did not become ready")
    yield base, flaky, app.state.services.demo_example
    server.should_exit = True
    thread.join(15)


def test_query_sites_and_nav2(live):
    base, _, example = live
    start = example["start"]
    with LampClient(base, timeout=30) as lamp:
        sites = lamp.sites()
        assert [s.site_id for s in sites] == ["sim-tiny"] and sites[0].levels[0].level_name == "L1"
        assert lamp.site("sim-tiny").levels[0].node_count > 0
        ps = pose_stamped_start(start["position"]["x"], start["position"]["y"], start["yaw"], level_name="L1")
        answer = lamp.query("sim-tiny", text=example["goal"]["text"], start=ps, options={"top_k": 2},
                            client_id="amr-07")
    assert answer.site_id == "sim-tiny" and len(answer.candidates or []) <= 2
    poses = to_nav2(answer)
    assert poses and all(p["header"]["frame_id"] == "map" for p in poses)
    assert poses[-1]["pose"] == answer.goal.pose.model_dump(mode="json")
    assert to_nav2(answer, leg=0) == poses


def test_async_client_against_the_service(live):
    import asyncio

    from lamp_client import USER_AGENT, AsyncLampClient

    base, _, example = live

    async def go():
        async with AsyncLampClient(base, timeout=30) as lamp:
            assert await lamp.ready()
            sites = await lamp.sites()
            answer = await lamp.query("sim-tiny", text=example["goal"]["text"], start=example["start"])
            return sites, answer

    sites, answer = asyncio.run(go())
    assert sites[0].site_id == "sim-tiny" and answer.site_id == "sim-tiny"
    assert to_nav2(answer)[-1]["pose"] == answer.goal.pose.model_dump(mode="json")
    assert USER_AGENT.startswith("lamp-client/")


def test_errors_raise_with_code(live):
    base, _, example = live
    with LampClient(base, retries=0) as lamp:
        with pytest.raises(LampApiError) as e:
            lamp.query("nowhere", text="a bench", start=example["start"])
        assert e.value.status == 404 and e.value.code == "UNKNOWN_SITE"
        with pytest.raises(LampApiError) as e:
            lamp.query("sim-tiny", text="a bench", start=pose_stamped_start(-900, -900, 0.0))
        assert e.value.code == "START_OFF_MAP" and e.value.errors[0]["pointer"] == "/start"


def test_retries_503_with_retry_after(live):
    base, flaky, example = live
    events = []
    with LampClient(base, retries=3, on_retry=events.append) as lamp:
        flaky.n, flaky.refused = 2, 0
        assert lamp.sites()[0].site_id == "sim-tiny"
    assert flaky.refused == 2 and [(e.reason, e.wait_s) for e in events] == [("503", 1.0), ("503", 1.0)]
    # Out of retries: the 503 problem is raised, and Retry-After waits are capped.
    events.clear()
    with LampClient(base, retries=1, max_retry_wait=0.25, on_retry=events.append) as lamp:
        flaky.n = 5
        with pytest.raises(LampApiError) as e:
            lamp.sites()
        assert e.value.status == 503 and e.value.code == "NOT_READY"
    assert [e.wait_s for e in events] == [0.25]
    flaky.n = 0


def test_timeout(live):
    base, _, _ = live
    with LampClient(base, timeout=1e-4, retries=0) as lamp:
        with pytest.raises(httpx.TimeoutException):  # retries=0: the timeout itself
            lamp.query("sim-tiny", text="a bench", start={"position": {"x": 29.0, "y": 8.0}, "yaw": 0.0})


def _props(spec: dict, name: str) -> dict:
    return spec["components"]["schemas"][name]["properties"]


# Fields of answer shape 2 (service 0.2.0) that a 0.1 service does not have yet.
SHAPE2 = {("Answer", "detail"), ("CoarsePath", "node_ids")}


def test_models_match_the_openapi(live):
    """The client models every field of the service's schemas, declares no field the service does not
    have (but answer shape 2's, against a 0.1 service), and requires none the service may omit."""
    from lamp_client import models as M

    spec = httpx.get(f"{live[0]}/openapi.json", timeout=10).json()
    api = tuple(int(x) for x in spec["info"]["version"].split(".")[:2])
    old = api < (0, 2)
    if not old:  # the client's version is in step with the API's
        import lamp_client

        assert tuple(int(x) for x in lamp_client.__version__.split(".")[:2]) == api
    pairs = {M.Answer: "QueryResponse", M.Goal: "GoalOut", M.Candidate: "CandidateOut", M.Start: "StartOut",
             M.CoarsePath: "CoarsePath", M.FinePath: "FinePath", M.NavPath: "NavPath", M.Leg: "Leg",
             M.PathNode: "PathNode", M.PoseStamped: "PoseStamped", M.Transition: "Transition",
             M.DoorPose: "DoorPose", M.Timing: "Timing", M.Site: "SitePublic", M.SiteLevel: "LevelPublic"}
    site_only = {"SitePublic", "LevelPublic"}  # the client reads what a robot needs of a site
    for model, schema in pairs.items():
        service = _props(spec, schema)
        extra = {f for f in set(model.model_fields) - set(service) if not (old and (model.__name__, f) in SHAPE2)}
        assert not extra, (model.__name__, extra)
        if schema not in site_only:
            assert not set(service) - set(model.model_fields), (model.__name__, set(service) - set(model.model_fields))
        required = set(spec["components"]["schemas"][schema].get("required", []))
        for f, info in model.model_fields.items():
            if info.is_required():
                assert f in required, (model.__name__, f)
