"""The studio app: opens the rig, builds the viser server and the panels, runs the render thread.

Layout (one page, the same state in every browser tab): a left column with STOP, Unlock,
the position readout and the live sensor (short, so STOP never scrolls away); the 3D
scene of the stage in the middle; tabs Jog | Goals | Jobs | Review on the right. Panels share a :class:`StudioState`; the render thread samples the
rig ``fps`` times a second and hands each panel the sample, and GUI callbacks only post
work (stage commands to the motion worker, jobs to the :class:`JobRunner`).

Only the studio's own page may connect: every request with a foreign ``Origin`` is refused
(:mod:`tactile_studio.studio.origin`, ``--allow-origin`` for others), and share links
(public tunnels) are hidden and refused.
"""

from __future__ import annotations

import errno
import ipaddress
import logging
import signal
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from tactile_studio.errors import ConfigError, TactileStudioError
from tactile_studio.rig import Rig, open_rig
from tactile_studio.studio.jogwire import WIRE_PATH
from tactile_studio.studio.origin import (
    OriginPolicy,
    check_allowed_origin,
    origin_checked_serve,
    refuse_share_links,
    verify_refuses_foreign_origins,
)
from tactile_studio.studio.state import StudioState

log = logging.getLogger(__name__)

LOOPBACK_NAMES = ("localhost",)
TRUTH_EVERY = 3  # the simulator's object pose (for the 3D view) every 3rd frame: ~10 Hz
NOTIFY_COLORS = {"error": "red", "warning": "yellow", "success": "green", "info": "blue"}
# The page's only style rules. viser's toasts (Mantine notifications, z-index 400) sit above its
# image modal (200) and covered the enlarged picture: while a modal is open they go under it.
# A long modal title wraps instead of running out of its header.
STUDIO_CSS = """
body:has(.mantine-Modal-content) .mantine-Notifications-root { z-index: 150 !important; }
.mantine-Modal-title { white-space: normal; overflow-wrap: anywhere; }
"""


class PortBusyError(TactileStudioError, OSError):
    """The requested port is taken; the studio never silently moves to another one."""


@dataclass(frozen=True)
class StudioConfig:
    """How the studio starts."""

    rig: str = "sim:ball"  # sim:ball | sim:stick | sim:die | path/to/rig.toml
    host: str = "127.0.0.1"  # this app moves a machine: listen on every interface only when asked
    port: int = 8080  # 0: any free port (tests)
    workspace: Path = Path("recordings")
    fps: float = 30.0  # live view rate; the spec asks for >= 25
    seed: int = 0
    # pages besides the studio's own that may connect (--allow-origin; e.g. a reverse proxy's https://...)
    allow_origins: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ConfigError(f"--port must be 0-65535, got {self.port!r}")
        if not 1.0 <= float(self.fps) <= 120.0:
            raise ConfigError(f"StudioConfig.fps must be 1-120, got {self.fps!r}")
        if isinstance(self.allow_origins, str):
            raise ConfigError(f"StudioConfig.allow_origins must be a tuple of URLs, got the string {self.allow_origins!r}")
        object.__setattr__(self, "allow_origins", tuple(check_allowed_origin(o) for o in self.allow_origins))


def host_warning(host: str) -> str | None:
    """A loud warning when ``host`` is reachable from other machines, else None."""
    if host in LOOPBACK_NAMES:
        return None
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        return (f"WARNING: listening on {host!r}: anyone who can reach that address can move the stage. "
                "Use --host 127.0.0.1 unless you mean it.")
    if addr.is_loopback:
        return None
    if addr.is_unspecified:
        return (f"WARNING: listening on every network interface ({host}): anyone on your network can open the "
                "studio and move the stage. Use --host 127.0.0.1 unless you mean it.")
    return (f"WARNING: listening on {host}: anyone who can reach that address can move the stage. "
            "Use --host 127.0.0.1 unless you mean it.")


def check_port_free(host: str, port: int) -> None:
    """Raise PortBusyError if ``host:port`` cannot be bound (same socket options as the server)."""
    if port == 0:
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # asyncio servers set it too (Unix)
        try:
            s.bind((host, port))
        except OSError as exc:
            if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                raise PortBusyError(f"port {port} on {host} is already in use (is another studio running?); "
                                    f"stop it or pass --port N") from None
            raise PortBusyError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None


class Studio:
    """The running studio. ``start()`` serves it; ``close()`` stops everything and releases the rig.

    Args:
        config: how to start.
        rig: an already open rig to drive (tests); by default ``open_rig(config.rig)``.
    """

    def __init__(self, config: StudioConfig, rig: Rig | None = None):
        self.config = config
        self._rig = rig
        self.server = None
        self.origin_hook = None  # the Origin check's counters (origin.ServeHook), once started
        self.state: StudioState | None = None
        self.runner = None
        self.panels: dict[str, object] = {}
        self._stop = threading.Event()
        self._render: threading.Thread | None = None
        self.frames_rendered = 0

    @property
    def port(self) -> int:
        return self.server.get_port() if self.server is not None else self.config.port

    @property
    def url(self) -> str:
        host = self.config.host
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        return f"http://{shown}:{self.port}"

    def start(self) -> Studio:
        import viser

        cfg = self.config
        check_port_free(cfg.host, cfg.port)
        rig = self._rig or open_rig(cfg.rig, seed=cfg.seed)
        self._rig = rig
        if rig.is_simulated:  # jogging should look like a machine moving, not a teleport
            rig.world.config.realtime = True  # type: ignore[attr-defined]
        policy = OriginPolicy.for_studio(cfg.host, cfg.allow_origins)
        try:
            with origin_checked_serve(policy) as hook:  # see origin.py: the one place viser is patched
                server = viser.ViserServer(host=cfg.host, port=cfg.port, label="tactile-studio", verbose=False)
        except BaseException:
            rig.close()
            raise
        if cfg.port != 0 and server.get_port() != cfg.port:  # viser moves on to the next free port by itself
            taken = server.get_port()
            server.stop()
            rig.close()
            raise PortBusyError(f"port {cfg.port} on {cfg.host} is already in use (viser offered {taken}); "
                                "stop the other server or pass --port N")
        self.server = server
        self.origin_hook = hook
        try:
            refuse_share_links(server)
            hook.verify()
            verify_refuses_foreign_origins(cfg.host, server.get_port())
            self._build(server, rig)
        except BaseException:
            server.stop()
            rig.close()
            raise
        self._render = threading.Thread(target=self._render_loop, name="studio-render", daemon=True)
        self._render.start()
        return self

    def _build(self, server, rig: Rig) -> None:
        from tactile_studio.studio.goals import GoalsPanel
        from tactile_studio.studio.job_runner import JobRunner
        from tactile_studio.studio.jobs import JobsPanel
        from tactile_studio.studio.jog import JogPanel
        from tactile_studio.studio.live import LivePanel
        from tactile_studio.studio.review import ReviewPanel
        from tactile_studio.studio.stage3d import Stage3D

        state = StudioState(rig, self.config.workspace)
        runner = JobRunner(state.hardware, after_failure=lambda job: state.lift_clear())
        state.cancel_jobs = runner.cancel
        state.set_notify_sink(self._notify_all, self._notify_others)
        self.state, self.runner = state, runner
        gui = server.gui
        gui.configure_theme(control_width="large", show_logo=False, show_share_button=False)
        gui.add_markdown(f"**tactile-studio** &nbsp; rig `{state.spec}` &nbsp; workspace `{state.workspace}`")
        gui.add_html(f"<style>{STUDIO_CSS}</style>")  # innerHTML applies a style element (it runs no script)
        warning = host_warning(self.config.host)
        for text in ([warning] if warning else []) + [f"WARNING: {w}" for w in getattr(rig, "warnings", [])]:
            gui.add_markdown(f"**{text}**")
        jog = JogPanel(state)
        # Left column: STOP, Unlock, the readout and the live sensor. It is short, so nothing
        # scrolls STOP out of sight; the tabs (right) may scroll freely.
        gui.main_panel.dock_right()
        live_panel = gui.add_panel()
        stage = Stage3D(server.scene, state, server.initial_camera)
        with live_panel.add_tab("Live", "camera"):
            jog.build_stop_bar(gui)
            live = LivePanel(gui, state.native_size, state=state)
            stage.add_pause_switch(gui)
        live_panel.dock_left()
        live_panel.set_width(360)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Jog", "arrows-move"):
            jog.build(gui)
        with tabs.add_tab("Goals", "photo"):
            goals = GoalsPanel(gui, state)
        with tabs.add_tab("Jobs", "player-play"):
            jobs = JobsPanel(gui, state, runner)
        with tabs.add_tab("Review", "movie"):
            review = ReviewPanel(gui, state, runner)
        self.panels = {"live": live, "jog": jog, "goals": goals, "jobs": jobs, "review": review, "stage3d": stage}
        # The jog wire: each tab's worker reports its jog presses here (see jogwire.py), and the 3D
        # view slows down for the slowest tab's frame rate.
        self.origin_hook.routes[WIRE_PATH] = jog.wire.handle_query
        stage.page_fps = jog.wire.slowest_fps

        # Every tab sees how many tabs are connected (they drive one machine and share its settings).
        def count_clients(_client) -> None:
            if not self._stop.is_set():  # the server stopping disconnects everyone: nobody left to tell
                jog.show_clients(len(server.get_clients()))  # a leaving client is already out of the list

        def connected(client) -> None:
            jog.connect(client)
            count_clients(client)

        async def jog_gone(client) -> None:  # on the event loop, at once: a closed tab's jog stops now
            jog.disconnect(client.client_id)

        server.on_client_connect(connected)
        server.on_client_disconnect(jog_gone)
        server.on_client_disconnect(count_clients)

    def _notify_all(self, title: str, body: str, level: str) -> None:
        self._notify_others(title, body, level, None)

    def _notify_others(self, title: str, body: str, level: str, skip_client: int | None) -> None:
        if self.server is None:
            return
        for client_id, client in self.server.get_clients().items():
            if client_id == skip_client:
                continue
            try:
                client.add_notification(title, body, color=NOTIFY_COLORS.get(level), with_close_button=True,
                                        auto_close_seconds=10.0 if level == "error" else 5.0)
            except Exception:  # a client that just left
                log.debug("notification to a client failed", exc_info=True)

    def _render_loop(self) -> None:
        """Sample the rig and draw every panel, ``fps`` times a second (only while someone watches)."""
        period = 1.0 / self.config.fps
        live, jog, stage = self.panels["live"], self.panels["jog"], self.panels["stage3d"]
        next_t = time.perf_counter()
        failures = 0
        while not self._stop.is_set():
            if not self.server.get_clients():
                self._stop.wait(0.1)  # nobody watching: leave the CPU to the jobs
                next_t = time.perf_counter()
                continue
            try:
                sample = self.state.sample(with_truth=self.frames_rendered % TRUTH_EVERY == 0)
                # One frame's updates travel as one message batch: the browser applies them in
                # one go, where separate batches cost it one React commit each
                with self.server.atomic():
                    live.update(sample)
                    jog.update(sample)
                    stage.update(sample)
                self.frames_rendered += 1
                failures = 0
            except Exception as exc:  # a camera hiccup must not end the live view
                failures += 1
                log.exception("render failed")
                if failures == 1:
                    self.state.notify("Live view", f"{exc.__class__.__name__}: {exc}", "error")
                self._stop.wait(min(2.0, 0.1 * failures))
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.perf_counter()  # fell behind: do not try to catch up

    def close(self) -> None:
        self._stop.set()
        if self._render is not None:
            self._render.join(timeout=5)
        if self.runner is not None:
            self.runner.cancel()
            self.runner.wait(timeout_s=30)
        if self.server is not None:
            self.server.stop()
        if self.state is not None:
            self.state.close()  # closes the rig
        elif self._rig is not None:
            self._rig.close()

    def __enter__(self) -> Studio:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def _stop_on_signals() -> None:
    """Ctrl-C and SIGTERM both stop the studio cleanly (the rig is closed).

    Set explicitly: a process started in the background by a non-interactive shell inherits
    an *ignored* SIGINT, and Python then installs no handler of its own.
    """
    if threading.current_thread() is not threading.main_thread():
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)


def serve(config: StudioConfig, *, announce=print) -> int:
    """Start the studio and serve until Ctrl-C (the CLI's default command)."""
    warning = host_warning(config.host)
    if warning:
        bar = "!" * min(100, len(warning))
        announce(f"{bar}\n{warning}\n{bar}")
    _stop_on_signals()
    studio = Studio(config).start()
    announce(f"tactile-studio: rig {config.rig}, workspace {Path(config.workspace).resolve()}")
    announce(f"open {studio.url} in a browser (Ctrl-C to stop)")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        announce("stopping")
    finally:
        studio.close()
    return 0
