"""Which web pages may talk to the studio: an ``Origin`` check in front of viser, and no share links.

A browser lets any web page open a WebSocket to ``ws://127.0.0.1:8080``; the only thing that
tells the server who is asking is the ``Origin`` header, which the browser always sends on
a WebSocket handshake and which a page cannot forge. viser accepts every Origin, so without
this check any site the user visits could jog the stage. The studio answers 403 to every
request (WebSocket or plain HTTP) whose Origin is not the studio's own page:

- ``http://127.0.0.1:PORT``, ``http://localhost:PORT``, ``http://[::1]:PORT`` and
  ``http://HOST:PORT`` for ``--host HOST``, where PORT is the port the request came in on;
- when listening on every interface (``--host 0.0.0.0`` or ``::``), also ``http://IP:PORT``
  for an IP literal equal to the request's ``Host``: the page was opened by address from
  another machine. A DNS-rebinding page has a host *name* as its origin, so it stays out;
- every ``--allow-origin URL`` (e.g. a reverse proxy's ``https://lab.example``).

A request **without** Origin is let through. Browsers send Origin on every WebSocket
handshake and every cross-site request that can change anything, so a missing one means a
non-browser client (a script, curl, a test) or a top-level page load, and those could reach
the port directly anyway; refusing them would only break scripts and the first page load.

**How it hooks into viser** (1.1; viser has no supported option for it): viser builds its
server inside ``ViserServer.__init__`` with ``websockets.asyncio.server.serve(...,
process_request=<viser's static file server>)``. :func:`origin_checked_serve` replaces
``websockets.asyncio.server.serve`` for the duration of that constructor (under a lock, then
restored) with a wrapper that puts :meth:`OriginPolicy.refusal` in front of viser's
``process_request``; websockets calls ``process_request`` for every HTTP request and every
WebSocket handshake, before the upgrade. If viser changes how it starts its server, the
wrapper is not called and :meth:`ServeHook.verify` raises at start-up; and
:func:`verify_refuses_foreign_origins` sends a request with a foreign Origin to the running
server and refuses to go on unless it gets 403, whatever the reason.

The same wrapper serves the studio's own HTTP routes (``ServeHook.routes``, path -> handler of the
query string; the jog wire's, :mod:`~tactile_studio.studio.jogwire`), behind the Origin check and
ahead of viser's static files.

Share links: viser's Share button asks share.viser.studio for a public tunnel to this port.
The button is hidden (``configure_theme(show_share_button=False)`` in the app) and
:func:`refuse_share_links` makes the server refuse the request a client sends anyway.
"""

from __future__ import annotations

import contextlib
import http
import http.client
import ipaddress
import logging
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from urllib.parse import urlsplit

from tactile_studio.errors import ConfigError

log = logging.getLogger(__name__)

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
DEFAULT_PORTS = {"http": 80, "https": 443}
PROBE_ORIGIN = "http://origin-check.invalid"  # .invalid never resolves (RFC 2606)
_PATCH_LOCK = threading.Lock()  # one viser server built at a time while serve() is replaced
_MAX_LOGGED = 32  # refused origins logged at warning level; later ones at debug (a page may retry forever)


def parse_origin(text: str) -> tuple[str, str, int]:
    """``scheme://host[:port]`` -> (scheme, host, port); lower case, IPv6 without brackets, default port filled in.

    Raises:
        ValueError: not an http(s) origin (``null``, a path, credentials, a bad port...).
    """
    parts = urlsplit(text.strip())
    scheme = parts.scheme.lower()
    if scheme not in DEFAULT_PORTS:
        raise ValueError(f"not an http or https origin: {text!r}")
    if parts.path not in ("", "/") or parts.query or parts.fragment or parts.username or parts.password:
        raise ValueError(f"an origin is scheme://host[:port] only, got {text!r}")
    host = parts.hostname  # lower-cased, brackets removed
    port = parts.port  # ValueError when out of range or not a number
    if not host:
        raise ValueError(f"no host in {text!r}")
    return scheme, host, port if port is not None else DEFAULT_PORTS[scheme]


def check_allowed_origin(url: str) -> str:
    """Validate one ``--allow-origin`` value; returns it as given, or raises ConfigError naming it."""
    try:
        parse_origin(url)
    except ValueError as exc:
        raise ConfigError(f"--allow-origin {url!r}: expected scheme://host[:port], e.g. "
                          f"http://192.168.1.20:8080 ({exc})") from None
    return url


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class OriginPolicy:
    """Which ``Origin`` values the studio accepts (see the module docstring).

    Args:
        hosts: host names / IPs accepted as ``http://HOST:<the port the request came in on>``.
        allowed: ``--allow-origin`` values as (scheme, host, port).
        any_interface: listening on every interface: also accept ``http://IP:PORT`` when IP
            equals the request's ``Host``.
    """

    hosts: frozenset[str]
    allowed: frozenset[tuple[str, str, int]] = frozenset()
    any_interface: bool = False

    @classmethod
    def for_studio(cls, host: str, allow_origins: Sequence[str] = ()) -> OriginPolicy:
        """The policy of a studio listening on ``host`` (its ``--host``) with ``--allow-origin`` values."""
        wildcard = host in WILDCARD_HOSTS
        hosts = set(LOOPBACK_HOSTS)
        if not wildcard:
            hosts.add(host.strip("[]").lower())
        return cls(hosts=frozenset(hosts), allowed=frozenset(parse_origin(o) for o in allow_origins),
                   any_interface=wildcard)

    def refusal(self, origins: Sequence[str], host_headers: Sequence[str], port: int) -> str | None:
        """None when a request with these ``Origin`` / ``Host`` headers, arriving on ``port``, is
        accepted; else why it is refused (sent back in the 403 body)."""
        if not origins:
            return None  # not a browser, or a top-level page load (see the module docstring)
        if len(origins) > 1:
            return "more than one Origin header"
        origin = origins[0]
        try:
            scheme, host, origin_port = parse_origin(origin)
        except ValueError:
            return f"Origin {origin!r} is not this studio's page"
        if (scheme, host, origin_port) in self.allowed:
            return None
        if scheme == "http" and origin_port == port:
            if host in self.hosts:
                return None
            if self.any_interface and _is_ip(host) and self._host_header_is(host_headers, host, port):
                return None
        return (f"Origin {origin} is not this studio's page; only the studio's own page may connect "
                f"(start it with --allow-origin {origin} to let that page in)")

    @staticmethod
    def _host_header_is(host_headers: Sequence[str], host: str, port: int) -> bool:
        if len(host_headers) != 1:
            return False
        try:
            parts = urlsplit(f"//{host_headers[0]}")
            return parts.hostname == host and (parts.port or DEFAULT_PORTS["http"]) == port
        except ValueError:
            return False


@dataclass
class ServeHook:
    """What :func:`origin_checked_serve` did; :meth:`verify` after building the viser server."""

    calls: int = 0
    refused: int = 0
    # the studio's own GET routes: path -> handler(query string) -> (HTTP status, text); filled in
    # after the server started (the wrapper looks them up for each request)
    routes: dict[str, Callable[[str], tuple[int, str]]] = field(default_factory=dict)
    _logged: set = field(default_factory=set)

    def verify(self) -> None:
        """Raise unless viser started its server through the wrapped ``serve()``."""
        if self.calls == 0:
            raise RuntimeError(
                "the studio's Origin check is not in place: viser did not start its server through "
                "websockets.asyncio.server.serve(), so any web page could drive the stage. This viser "
                "version changed its internals: install the version in pyproject.toml or update "
                "tactile_studio/studio/origin.py.")


@contextlib.contextmanager
def origin_checked_serve(policy: OriginPolicy) -> Iterator[ServeHook]:
    """While the block runs, ``websockets.asyncio.server.serve`` checks ``policy`` before viser's own
    ``process_request``. Build the ``viser.ViserServer`` inside the block (its constructor starts the
    server and returns once it listens), then call ``hook.verify()``.
    """
    import websockets.asyncio.server as ws_server

    hook = ServeHook()
    with _PATCH_LOCK:
        original = ws_server.serve

        def serve(*args, **kwargs):
            # Must never raise: it runs in viser's server thread, whose failure would leave
            # ViserServer() waiting forever. A wrapper that was not called is caught by verify().
            kwargs["process_request"] = _checked(policy, kwargs.get("process_request"), hook)
            hook.calls += 1
            return original(*args, **kwargs)

        ws_server.serve = serve
        try:
            yield hook
        finally:
            ws_server.serve = original


def _checked(policy: OriginPolicy, inner, hook: ServeHook):
    """viser's ``process_request`` (``inner``, may be None) behind the Origin check."""

    def process_request(connection, request):
        headers = request.headers
        why = policy.refusal(headers.get_all("Origin"), headers.get_all("Host"), connection.local_address[1])
        if why is not None:
            hook.refused += 1
            origin = ", ".join(headers.get_all("Origin"))
            if origin != PROBE_ORIGIN and origin not in hook._logged and len(hook._logged) < _MAX_LOGGED:
                hook._logged.add(origin)
                log.warning("refused a connection from a page at %s: %s", origin, why)
            else:
                log.debug("refused %s %s: %s", origin, request.path, why)
            return connection.respond(http.HTTPStatus.FORBIDDEN, f"tactile-studio: {why}\n")
        path, _, query = request.path.partition("?")
        route = hook.routes.get(path)
        if route is not None:
            try:
                status, text = route(query)
            except Exception:  # a route's fault must not take the server's request handling down
                log.exception("the studio's route %s failed", path)
                status, text = http.HTTPStatus.INTERNAL_SERVER_ERROR, "tactile-studio: internal error\n"
            response = connection.respond(status, text)
            response.headers["Cache-Control"] = "no-store"
            return response
        return None if inner is None else inner(connection, request)

    return process_request


def verify_refuses_foreign_origins(host: str, port: int, *, timeout_s: float = 5.0) -> None:
    """Ask the running server for ``/`` with a foreign Origin; raise RuntimeError unless it answers 403."""
    probe_host = {"0.0.0.0": "127.0.0.1", "": "127.0.0.1", "::": "::1"}.get(host, host)
    conn = http.client.HTTPConnection(probe_host, port, timeout=timeout_s)
    try:
        conn.request("GET", "/", headers={"Origin": PROBE_ORIGIN})
        status = conn.getresponse().status
    except OSError as exc:
        raise RuntimeError(f"could not check the studio's Origin check on {probe_host}:{port}: {exc}") from None
    finally:
        conn.close()
    if status != http.HTTPStatus.FORBIDDEN:
        raise RuntimeError(f"the studio's Origin check is not working: a request from {PROBE_ORIGIN} got "
                           f"HTTP {status}, not 403; refusing to serve a stage that any web page could drive")


def refuse_share_links(server) -> None:
    """Make ``server`` (a viser.ViserServer) refuse share-link requests: nothing tunnels the stage to the internet.

    viser dispatches a client's ``ShareUrlRequest`` to ``server.request_share_url``, looked up
    when the message arrives, so an instance attribute takes its place.
    """
    if not callable(getattr(server, "request_share_url", None)):
        raise RuntimeError("viser's ViserServer.request_share_url is gone: check that its share links are still "
                           "refused and update tactile_studio/studio/origin.py")

    def refuse(*args, **kwargs) -> None:
        log.warning("refused a share-link request: the studio is never tunnelled to the internet")
        return None

    server.request_share_url = refuse
