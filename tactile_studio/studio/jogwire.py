"""The jog wire: jog presses that reach the server while the page is too busy to send them.

Why. viser's button sends its "still held" messages from a ``setInterval`` on the page's main
thread, and every GUI message through a sender that waits on a 50 ms ``setTimeout``. A page
that draws its 3D view in software (no GPU) on a loaded machine runs long tasks back to back
(measured in headless Chromium with two busy processes on 2 cores: 94-99 % of the time in long
tasks, one of 22 s), and timers and worker messages wait behind them: a 66 ms interval fired once
in 7 s, so the server's deadman stopped every hold after 1 mm, and a click took 9.6 s to arrive.
Input events are the exception: the browser runs them ahead of other work (a pointerup reached
the page's handler within 0.3 s on that page).

How. A page script (:data:`WIRE_JS`, given to each tab with its own token) hands the jog
buttons' pointerdown, pointerup and click to a Web Worker, which runs on its own thread: it sends
the press, a "held" message every ``TICK_S`` once the press has lasted ``HOLD_START_S`` (0.4 s), and the
release, as plain GET requests to ``WIRE_PATH`` on the studio's own port (behind the Origin
check, :mod:`~tactile_studio.studio.origin`), one at a time and in order. Each message carries the
press's duration on the worker's clock, so the server tells a tap from a hold by the page's time,
not by when the messages came. The keyboard's presses take this path too: they are pointer
events on the same buttons (:data:`~tactile_studio.studio.jog.KEYBOARD_JS`).

The server (:class:`JogWire`) keeps the 0.5 s deadman (``JOG_DEADMAN_S``): the worker's timer
does not starve with the page, so a hold on a busy page keeps its jog alive, and a page or
connection that goes silent still stops it within 0.5 s. A tab that closes or navigates away
stops its jog at once (its pagehide sends ``gone`` where the browser runs it, and its websocket
closes: :meth:`JogWire.client_gone`). A tab whose script runs says so first
(``hello``); from then on the server ignores that tab's viser hold and click messages on the jog
buttons, so each press counts once. A tab whose script never runs (blocked, or no Worker) jogs
through viser's messages as before (:class:`~tactile_studio.studio.jog.PressTracker`).

The worker also reports the page's frame rate once a second (the animation frames its main
thread drew, counted in the worker, so a blocked page reports 0), for the 3D view's throttle
(:class:`~tactile_studio.studio.stage3d.SceneThrottle`).
"""

from __future__ import annotations

import html
import json
import math
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import parse_qs

from tactile_studio.studio.motion import Jog

WIRE_PATH = "/tactile-jog"  # the studio's one HTTP route of its own (see origin.py)
LABELS = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")
TICK_S = 0.1  # a held button says so this often: five times per deadman (0.5 s)
FETCH_TIMEOUT_S = 2.0  # a request the studio has not answered by then is given up (the deadman has acted)
FPS_FRESH_S = 3.0  # a page's frame rate older than this is no longer the page's


# -- the page's side -------------------------------------------------------------------------------
# The worker: its own thread, its own timers. Requests go one at a time, in order (a release never
# overtakes the press it ends); a "held" or "fps" still waiting is replaced by the newer one.
WORKER_JS = """
let url = null, token = null, tickMs = 100, holdMs = 400, frames = 0, visible = true, lost = false, busy = false;
const presses = new Map();  // label -> {down: worker clock ms, timer}
const queue = [];
const now = () => performance.now();
const pump = () => {
  if (busy || queue.length === 0) return;
  busy = true;
  const q = queue.shift();
  const abort = new AbortController();
  const timer = setTimeout(() => abort.abort(), %(timeout_ms)d);
  fetch(url + "?" + new URLSearchParams({t: token, ...q}), {cache: "no-store", signal: abort.signal})
    .then((r) => {
      if (!r.ok) throw new Error("HTTP " + r.status);
      if (lost) { lost = false; postMessage({type: "ok"}); }
    })
    .catch((err) => { if (!lost) { lost = true; postMessage({type: "lost", why: String(err)}); } })
    .finally(() => { clearTimeout(timer); busy = false; pump(); });
};
const send = (q) => {
  if (q.e === "held" || q.e === "fps") {
    const i = queue.findIndex((o) => o.e === q.e && o.b === q.b);
    if (i >= 0) queue.splice(i, 1);
  }
  queue.push(q);
  pump();
};
const end = (label, atMs) => {  // the press of this button is over: stop its ticks; its duration
  const p = presses.get(label);
  if (!p) return null;
  clearTimeout(p.timer); clearInterval(p.timer);
  presses.delete(label);
  return Math.max(0, Math.round(atMs - p.down));
};
onmessage = (e) => {
  const m = e.data;
  if (m.type === "start") {
    ({url, token, tickMs, holdMs} = m);
    send({e: "hello"});
    setInterval(() => { send({e: "fps", v: visible ? frames : -1}); frames = 0; }, 1000);
  } else if (m.type === "frame") {
    frames += 1;
  } else if (m.type === "visible") {
    visible = m.visible;
  } else if (m.type === "down") {
    const at = now() - m.agoMs;  // when the button went down (the page may have handled it late)
    const ms = end(m.label, at);
    if (ms !== null) send({e: "up", b: m.label, ms});  // an earlier press whose release was lost
    const p = {down: at, timer: null};
    const tick = () => send({e: "held", b: m.label, ms: Math.round(now() - p.down)});
    p.timer = setTimeout(() => { tick(); p.timer = setInterval(tick, tickMs); }, Math.max(0, holdMs - m.agoMs));
    presses.set(m.label, p);
    send({e: "down", b: m.label});
  } else if (m.type === "up") {
    const ms = end(m.label, now() - m.agoMs);
    if (ms !== null) send({e: "up", b: m.label, ms});
  } else if (m.type === "click") {
    send({e: "click", b: m.label});
  }
};
"""

# The page script, run by an <img> whose load fails (as KEYBOARD_JS; viser renders add_html with
# innerHTML, which runs no <script>). Its listeners go in once per page; a new token (the page
# reconnected to a restarted studio) replaces the worker.
WIRE_JS = """
(() => {
  const token = %(token)s;
  const wire = window.__tactileJogWire || (window.__tactileJogWire = {token: null, worker: null});
  if (wire.token === token) return;
  if (wire.worker) wire.worker.terminate();
  wire.token = token;
  try {
    wire.worker = new Worker(window.URL.createObjectURL(new Blob([%(worker)s], {type: "text/javascript"})));
  } catch (err) {
    wire.worker = null;
    console.warn("tactile-studio: no Web Worker, jog presses go through viser's own messages", err);
    return;
  }
  wire.worker.onmessage = (e) => {
    const el = document.getElementById(%(status)s);
    if (e.data.type === "lost" && el) {
      el.textContent = "Jogging: the studio does not answer (" + e.data.why + "); reload the page";
      el.style.color = "#c92a2a";
    }
  };
  const url = new window.URL(%(path)s, location.href).href;
  wire.worker.postMessage({type: "start", url, token, tickMs: %(tick_ms)d, holdMs: %(hold_ms)d});
  const post = (m) => { if (wire.worker) wire.worker.postMessage(m); };
  post({type: "visible", visible: !document.hidden});
  if (wire.installed) return;
  wire.installed = true;
  const labels = new Set(%(labels)s);
  const jogButton = (el) => {
    const b = el && el.closest ? el.closest("button") : null;
    return b && labels.has(b.textContent.trim()) ? b : null;
  };
  const ago = (e) => Math.max(0, performance.now() - e.timeStamp);  // how late the page got the event
  let pressed = null;  // {label, pointerId}
  window.addEventListener("pointerdown", (e) => {
    const b = e.button === 0 ? jogButton(e.target) : null;
    if (!b || b.disabled) return;
    if (pressed) post({type: "up", label: pressed.label, agoMs: ago(e)});
    pressed = {label: b.textContent.trim(), pointerId: e.pointerId};
    post({type: "down", label: pressed.label, agoMs: ago(e)});
  }, true);
  const end = (e) => {
    if (!pressed || e.pointerId !== pressed.pointerId) return;
    post({type: "up", label: pressed.label, agoMs: ago(e)});
    pressed = null;
  };
  for (const type of ["pointerup", "pointercancel", "lostpointercapture"]) window.addEventListener(type, end, true);
  window.addEventListener("click", (e) => {  // a tap's click (or Enter on a focused button): the server steps
    const b = jogButton(e.target);
    if (b && !b.disabled) post({type: "click", label: b.textContent.trim()});
  }, true);
  document.addEventListener("visibilitychange", () => post({type: "visible", visible: !document.hidden}));
  // Closing or leaving the page ends its presses at once: a keepalive request outlives the page (and
  // its worker, whose requests die with it), and it comes before the websocket closes.
  window.addEventListener("pagehide", () => {
    pressed = null;
    const params = new URLSearchParams({t: wire.token, e: "gone"});
    fetch(url + "?" + params, {keepalive: true, cache: "no-store"}).catch(() => {});
  });
  const frame = () => { post({type: "frame"}); requestAnimationFrame(frame); };
  requestAnimationFrame(frame);
})();
"""


def wire_html(token: str, *, hold_start_s: float, status_id: str) -> str:
    """The hidden element that carries the page script (:data:`WIRE_JS`) with this tab's ``token``;
    ``hold_start_s``: a press this long is a hold; ``status_id``: the element that says when the wire failed."""
    worker = WORKER_JS % {"timeout_ms": round(FETCH_TIMEOUT_S * 1000)}
    script = WIRE_JS % {"token": json.dumps(token), "worker": json.dumps(worker), "status": json.dumps(status_id),
                        "path": json.dumps(WIRE_PATH.lstrip("/")), "tick_ms": round(TICK_S * 1000),
                        "hold_ms": round(hold_start_s * 1000), "labels": json.dumps(LABELS)}
    return f'<img src="data:," alt="" style="display: none" onerror="{html.escape(script, quote=True)}">'


# -- the server's side -----------------------------------------------------------------------------
def _finite(text: str, name: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {text!r}")
    return value


@dataclass
class _Page:
    client_id: int
    wired: bool = False  # its script said hello: its presses come by the wire only
    fps: float | None = None  # the page's latest frame rate (None: unknown, or the tab is hidden)
    fps_at_s: float = 0.0


@dataclass
class _WirePress:
    jog: Jog | None = None
    jogged: bool = False  # it became a hold: its click makes no step


class JogWire:
    """The server's end of the wire: one token per browser tab, and the presses its worker reports.

    Keys are ``(client_id, label)``, as :class:`~tactile_studio.studio.jog.PressTracker`'s, so the
    callbacks are the jog panel's. Thread-safe; :meth:`handle_query` runs on viser's event loop, and
    the callbacks only post work.

    Args:
        start_jog: called with the key when a press becomes a hold; returns the running Jog.
        step: called with the key for a tap.
        hold_start_s: a press this long is a hold (shorter: a tap).
        status_id: the page element that says when the wire failed (the keys' status line).
    """

    def __init__(self, start_jog: Callable[[tuple], Jog], step: Callable[[tuple], None], *, hold_start_s: float,
                 status_id: str):
        self._start_jog, self._step = start_jog, step
        self.hold_start_s, self._status_id = hold_start_s, status_id
        self._pages: dict[str, _Page] = {}  # token -> the tab
        self._presses: dict[tuple, _WirePress] = {}
        self._ended: dict[tuple, bool] = {}  # key -> its last press was a tap (its click steps)
        self._lock = threading.Lock()

    def page_html(self, client_id: int) -> str:
        """A new token for this tab, and the element that starts its script (add it to the tab's GUI)."""
        token = secrets.token_urlsafe(18)
        with self._lock:
            self._pages[token] = _Page(client_id)
        return wire_html(token, hold_start_s=self.hold_start_s, status_id=self._status_id)

    def carries(self, client_id: int | None) -> bool:
        """This tab's presses come by the wire (ignore its viser hold and click messages)."""
        with self._lock:
            return any(p.wired and p.client_id == client_id for p in self._pages.values())

    def client_gone(self, client_id: int) -> None:
        """The tab's connection closed: its jogs stop now, and its token is void."""
        with self._lock:
            for token in [t for t, p in self._pages.items() if p.client_id == client_id]:
                del self._pages[token]
            self._end_presses(client_id)

    def _end_presses(self, client_id: int) -> None:
        for key in [k for k in self._presses if k[0] == client_id]:
            press = self._presses.pop(key)
            if press.jog is not None:
                press.jog.release()
        for key in [k for k in self._ended if k[0] == client_id]:
            del self._ended[key]

    def slowest_fps(self, now_s: float | None = None) -> float | None:
        """The lowest frame rate a visible tab reported in the last ``FPS_FRESH_S`` (None: no report)."""
        now_s = time.monotonic() if now_s is None else now_s
        with self._lock:
            rates = [p.fps for p in self._pages.values() if p.fps is not None and now_s - p.fps_at_s <= FPS_FRESH_S]
        return min(rates) if rates else None

    def handle_query(self, query: str) -> tuple[int, str]:
        """One request to ``WIRE_PATH`` (its query string); returns (HTTP status, text)."""
        fields = {k: v[-1] for k, v in parse_qs(query).items()}
        try:
            ms, fps = (_finite(fields[name], name) if name in fields else None for name in ("ms", "v"))
            return self.message(fields.get("t", ""), fields.get("e", ""), fields.get("b"),
                                None if ms is None else ms / 1000.0, fps)
        except ValueError as exc:
            return 400, f"tactile-studio: {exc}\n"

    def message(self, token: str, event: str, label: str | None = None, held_s: float | None = None,
                fps: float | None = None, now_s: float | None = None) -> tuple[int, str]:
        """One message from a tab: ``hello``, ``fps`` (``fps``), ``down``, ``held`` and ``up`` (``label``,
        ``held_s``: how long the button has been down, on the page's clock), ``click`` (``label``) or
        ``gone`` (the page is closing)."""
        now_s = time.monotonic() if now_s is None else now_s
        with self._lock:
            page = self._pages.get(token)
            if page is None:
                return 403, "tactile-studio: unknown page (reload it)\n"
            if event == "hello":
                page.wired = True
                return 204, ""
            if event == "fps":
                page.fps = None if fps is None or fps < 0 else fps
                page.fps_at_s = now_s
                return 204, ""
            if event == "gone":  # the page is closing: its websocket will close soon, its jogs stop now
                self._end_presses(page.client_id)
                return 204, ""
            if label not in LABELS or event not in ("down", "held", "up", "click"):
                raise ValueError(f"unknown jog message {event!r} for {label!r}")
            self._press_event((page.client_id, label), event, held_s)
        return 204, ""

    def _press_event(self, key: tuple, event: str, held_s: float | None) -> None:
        """One press message (under the lock; the callbacks only post work)."""
        if event == "down":
            self._ended.pop(key, None)
            old = self._presses.pop(key, None)
            if old is not None and old.jog is not None:
                old.jog.release()  # an earlier press whose release was lost
            self._presses[key] = _WirePress()
        elif event == "held":
            press = self._presses.setdefault(key, _WirePress())
            if held_s is None or held_s < self.hold_start_s:
                return
            if press.jog is not None and not press.jog.deadman_fired:
                press.jog.keep_alive()
                return
            # A new hold, or one whose messages stalled past the deadman while the user still holds
            press.jogged = True
            press.jog = self._start_jog(key)
        elif event == "up":
            press = self._presses.pop(key, None) or _WirePress()
            self._ended[key] = not press.jogged and (held_s or 0.0) < self.hold_start_s
            if press.jog is not None:
                press.jog.release()
        elif self._ended.pop(key, True):  # a click: after a tap's up, or on its own (Enter on the button)
            self._step(key)
