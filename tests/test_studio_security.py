"""No web page but the studio's own may drive the stage; no share link tunnels it out.

A scripted viser client (the browser's protocol without a browser) connects, reads the GUI
the server sends, and clicks "+X" as a page would. From the studio's own origin the stage
moves (so the route is real); from a foreign origin the handshake is refused and nothing
moves. The in-browser check (a page at another origin in Chromium) is in test_studio_browser.py.
"""

from __future__ import annotations

import contextlib
import html
import http.client
import logging
import re
import time

import msgspec
import pytest
import viser
import websockets.exceptions
import websockets.sync.client
import zstandard
from viser import _messages

from tactile_studio.cli import STUDIO_PREFIX, build_parser
from tactile_studio.errors import ConfigError
from tactile_studio.studio import app as studio_app
from tactile_studio.studio.app import Studio, StudioConfig, check_port_free
from tactile_studio.studio.origin import OriginPolicy, ServeHook, check_allowed_origin, parse_origin
from tests.support import free_port, wait_until

EVIL = "http://evil.example"


class ScriptedClient:
    """Speaks viser's WebSocket protocol as its page does: read the GUI, send a camera, click buttons."""

    def __init__(self, port: int, origin: str | None):
        self.ws = websockets.sync.client.connect(f"ws://127.0.0.1:{port}", origin=origin, open_timeout=10,
                                                 subprotocols=[f"viser-v{viser.__version__}"])
        self._zstd = zstandard.ZstdDecompressor()

    def close(self) -> None:
        self.ws.close()

    def send(self, message) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def button(self, label: str, timeout_s: float = 15.0) -> str:
        """The uuid of the button labelled ``label``, from the messages the server sends."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self._batch(timeout_s):
                if m.get("type") == "GuiButtonMessage" and m["props"]["label"] == label:
                    return m["uuid"]
        raise AssertionError(f"no {label!r} button arrived")

    def hello(self) -> None:
        """The camera message a page sends first; viser counts a client as connected after it."""
        self.send(_messages.ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 1.0), fov=1.0,
                                                near=0.01, far=100.0, image_height=600, image_width=800,
                                                look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0)))

    def click(self, uuid: str) -> None:
        self.send(_messages.GuiUpdateMessage(uuid=uuid, updates={"value": True}))

    def jog_wire_token(self, timeout_s: float = 15.0) -> str:
        """This tab's jog-wire token, from the page script the server gives it (after :meth:`hello`)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self._batch(timeout_s):
                found = re.search(r'const token = "([^"]+)"', html.unescape(str(m.get("props", {}).get("content"))))
                if m.get("type") == "GuiHtmlMessage" and found:
                    return found.group(1)
        raise AssertionError("no jog wire script arrived")

    def _batch(self, timeout_s: float) -> list:
        """The next message batch the server sends: [raw size][compressed size][zstd msgpack][buffers]."""
        raw = self.ws.recv(timeout=timeout_s)
        size = int.from_bytes(raw[8:16], "little")
        return msgspec.msgpack.decode(self._zstd.decompress(
            raw[16:16 + size], max_output_size=int.from_bytes(raw[:8], "little")))["messages"]


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    s = Studio(StudioConfig(rig="sim:ball", port=free_port(), workspace=tmp_path_factory.mktemp("ws"))).start()
    yield s
    s.close()


def x_mm(studio) -> float:
    return float(studio.state.rig.stage.position_mm[0])


def http_status(port: int, origin: str | None, path: str = "/") -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request("GET", path, headers={"Origin": origin} if origin else {})
        return conn.getresponse().status
    finally:
        conn.close()


# -- the policy ---------------------------------------------------------------------------------
def test_parse_origin_and_allow_origin_validation():
    assert parse_origin("http://LocalHost:8080") == ("http", "localhost", 8080)
    assert parse_origin("http://[::1]:8080") == ("http", "::1", 8080)
    assert parse_origin("https://lab.example") == ("https", "lab.example", 443)
    for bad in ("null", "file://", "http://x:99999", "http://x/path", "http://u:p@x", "ws://x:1", ""):
        with pytest.raises(ValueError):
            parse_origin(bad)
    assert check_allowed_origin("https://lab.example/") == "https://lab.example/"
    with pytest.raises(ConfigError, match="--allow-origin"):
        check_allowed_origin("lab.example")
    with pytest.raises(ConfigError, match="--allow-origin 'evil'"):
        StudioConfig(allow_origins=("evil",))
    args = build_parser().parse_args(["--allow-origin", "http://a.example:1", "--allow-origin", "http://b.example"])
    assert getattr(args, f"{STUDIO_PREFIX}allow_origin") == ["http://a.example:1", "http://b.example"]
    assert build_parser().parse_args(["studio", "--allow-origin", EVIL]).allow_origin == [EVIL]


def test_policy_accepts_only_the_studios_own_page():
    local = OriginPolicy.for_studio("127.0.0.1")
    assert local.refusal([], [], 8080) is None  # no Origin: a script, or the first page load
    for ok in ("http://127.0.0.1:8080", "http://localhost:8080", "http://[::1]:8080"):
        assert local.refusal([ok], ["127.0.0.1:8080"], 8080) is None, ok
    for bad in (EVIL, "http://127.0.0.1:3000", "https://127.0.0.1:8080", "null", "http://evil.example:8080"):
        assert local.refusal([bad], ["127.0.0.1:8080"], 8080), bad
    assert "more than one" in local.refusal(["http://127.0.0.1:8080", EVIL], [], 8080)
    assert "--allow-origin http://evil.example" in local.refusal([EVIL], [], 8080)

    named = OriginPolicy.for_studio("192.168.1.20", ["https://lab.example"])
    assert named.refusal(["http://192.168.1.20:8080"], [], 8080) is None
    assert named.refusal(["https://lab.example"], [], 8080) is None
    assert named.refusal(["http://10.0.0.9:8080"], ["10.0.0.9:8080"], 8080)  # not our --host

    # every interface: a page opened by IP from another machine is in, a rebinding name is not
    anywhere = OriginPolicy.for_studio("0.0.0.0")
    assert anywhere.refusal(["http://10.0.0.9:8080"], ["10.0.0.9:8080"], 8080) is None
    assert anywhere.refusal(["http://10.0.0.9:8080"], ["10.0.0.5:8080"], 8080)  # someone else's host
    assert anywhere.refusal(["http://rebind.example:8080"], ["rebind.example:8080"], 8080)


# -- the running studio --------------------------------------------------------------------------
def test_scripted_client_from_the_studios_origin_can_jog(studio):
    client = ScriptedClient(studio.port, f"http://127.0.0.1:{studio.port}")
    try:
        plus_x = client.button("+X")
        client.hello()
        x0 = x_mm(studio)
        client.click(plus_x)
        wait_until(lambda: x_mm(studio) > x0 + 0.9, what="the scripted +X click to move the stage")
        wait_until(studio.state.motion_idle, what="the move to finish")
    finally:
        client.close()


def test_the_jog_wire_needs_the_studios_origin_and_the_tabs_own_token(studio):
    own = f"http://127.0.0.1:{studio.port}"
    client = ScriptedClient(studio.port, own)
    try:
        client.hello()
        token = client.jog_wire_token()
        tap = [f"/tactile-jog?t={token}&e={e}&b=%2BX{extra}" for e, extra in
               (("down", ""), ("up", "&ms=120"), ("click", ""))]
        x0 = x_mm(studio)
        assert [http_status(studio.port, EVIL, path) for path in tap] == [403, 403, 403]  # a foreign page
        assert http_status(studio.port, own, tap[0].replace(token, "guessed")) == 403  # a page without the token
        time.sleep(0.5)
        assert studio.state.motion_idle() and x_mm(studio) == pytest.approx(x0, abs=1e-6)
        assert http_status(studio.port, own, f"/tactile-jog?t={token}&e=hello") == 204
        assert [http_status(studio.port, own, path) for path in tap] == [204, 204, 204]  # the tab itself: a tap
        wait_until(lambda: x_mm(studio) > x0 + 0.9, what="the wire's +X tap to step the stage")
        wait_until(studio.state.motion_idle, what="the step to finish")
    finally:
        client.close()


def test_foreign_origin_is_refused_and_the_stage_does_not_move(studio):
    x0 = x_mm(studio)
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        ScriptedClient(studio.port, EVIL)
    assert refused.value.response.status_code == 403
    assert b"evil.example" in refused.value.response.body
    assert studio.state.motion_idle() and x_mm(studio) == pytest.approx(x0, abs=1e-6)
    assert studio.origin_hook.refused >= 2  # this one and the start-up self-check


def test_missing_origin_is_a_script_and_is_accepted(studio):
    client = ScriptedClient(studio.port, None)  # websockets sends no Origin unless asked to
    try:
        assert client.button("STOP")
    finally:
        client.close()


def test_plain_http_with_a_foreign_origin_is_refused(studio):
    assert http_status(studio.port, None) == 200  # the browser's page load carries no Origin
    assert http_status(studio.port, f"http://localhost:{studio.port}") == 200
    assert http_status(studio.port, EVIL) == 403


def test_share_link_requests_are_refused(studio, monkeypatch, caplog):
    tunnels = []
    monkeypatch.setattr("viser._viser.ViserTunnel", lambda *a, **k: tunnels.append(a))  # never the network
    client = ScriptedClient(studio.port, f"http://127.0.0.1:{studio.port}")
    try:
        client.button("STOP")
        with caplog.at_level(logging.WARNING, logger="tactile_studio.studio.origin"):
            client.send(_messages.ShareUrlRequest())
            wait_until(lambda: "refused a share-link request" in caplog.text, what="the share request's refusal")
    finally:
        client.close()
    assert tunnels == []


def test_allow_origin_lets_the_named_page_in(tmp_path):
    s = Studio(StudioConfig(port=free_port(), workspace=tmp_path, allow_origins=(EVIL,))).start()
    try:
        client = ScriptedClient(s.port, EVIL)
        try:
            assert client.button("+X")
        finally:
            client.close()
        with pytest.raises(websockets.exceptions.InvalidStatus):
            ScriptedClient(s.port, "http://other.example").close()
    finally:
        s.close()


def test_start_fails_loudly_when_the_check_is_not_in_place(tmp_path, monkeypatch):
    with pytest.raises(RuntimeError, match="did not start its server through"):
        ServeHook().verify()

    @contextlib.contextmanager
    def not_installed(policy):
        yield ServeHook(calls=1)  # claims to be in place, checks nothing: the live probe must catch it

    monkeypatch.setattr(studio_app, "origin_checked_serve", not_installed)
    port = free_port()
    with pytest.raises(RuntimeError, match="Origin check is not working"):
        Studio(StudioConfig(port=port, workspace=tmp_path)).start()
    check_port_free("127.0.0.1", port)  # and nothing is left listening
