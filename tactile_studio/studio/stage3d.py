"""Stage 3D: the CNC stage (base, gantry, x carriage, z carriage with the sensor) and the
task's object in the viser scene, moving live with the stage; the travel box; a gizmo,
limited to the travel box, to drag the sensor to a target.

The scene is in centimetres (``SCALE`` per mm) so that viser's default camera and grid
suit a bench-top machine. Machine coordinates are the simulator's: table at z = 0, +z up,
the stage position is the centre of the undeformed gel surface.

A browser without a GPU draws the scene in software, and every scene update makes it redraw
for a while (viser draws on demand: 250 ms of frames after each change), which held the live
image at 1-11 fps on such a machine and starved the page's timers. So the scene throttles
itself (:class:`SceneThrottle`): while the machine (or the object) moves it follows at most
``MOVING_SCENE_HZ`` times a second, and less often while the slowest tab reports a frame rate
under ``SLOW_PAGE_FPS`` (the jog wire's report, :mod:`~tactile_studio.studio.jogwire`); once
everything is still it shows the true final pose at once.

The default lights cast no shadows. Drawn in software, a page composites the 3D view by reading
its pixels back, and the page's main thread waits for that frame to be drawn: with viser's
shadows on, a median of 498 ms per frame and up to 827 (Chromium's trace, a 3 s hold with two busy
processes on 2 cores), without them 205 and up to 254. A release of a jog button waits for that frame to end
(CI saw 1.3 s), and the shadows under a box on a plate show little.

"Pause 3D view" (:meth:`Stage3D.add_pause_switch`) hides the scene and stops sending it
updates: the live image gets the browser to itself; resumed, the scene catches up at once.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from tactile_studio.rig import Limits
from tactile_studio.studio.state import Sample, StudioState
from tactile_studio.tasks import task_spec

SCALE = 0.1  # scene units per mm (scene in cm)
BEAM_Z_MM = 95.0  # height of the gantry beam's centre
BEAM_Y_MM = 26.0  # the beam runs behind the sensor
POST_X_MM = 75.0
SENSOR_BODY_MM = (36.0, 28.0, 30.0)  # the sensor housing above the gel, x y z
GEL_MM = (32.0, 24.0)  # the gel pad (the camera's field of view)
MIN_MOVE_MM = 0.005  # the scene is updated only when something moved at least this much
MOVING_SCENE_HZ = 5.0  # while things move the scene follows at most this often (each change costs 250 ms of frames)
SLOW_PAGE_FPS = 20.0  # a tab drawing fewer frames a second is busy: the scene backs off further...
MAX_SCENE_PERIOD_S = 4.0  # ...to at most one update this often while moving
RELAX_AFTER_S = 5.0  # the back-off halves after this long without a slow report


class SceneThrottle:
    """When a moving scene may be sent again: every ``period_s``, which grows while a page is slow.

    The period is ``1 / MOVING_SCENE_HZ`` while the pages keep up; a report under
    ``SLOW_PAGE_FPS`` raises it at once to ``base * SLOW_PAGE_FPS / fps`` (a page at 2 fps: 2 s,
    capped at ``MAX_SCENE_PERIOD_S``), and it halves back after each ``RELAX_AFTER_S`` without a
    slow report, so a page that recovers because the scene backed off does not set it racing again.
    Stage3D reports only while things move, so the back-off carries over from one jog to the next.
    """

    def __init__(self, *, base_period_s: float = 1.0 / MOVING_SCENE_HZ, slow_fps: float = SLOW_PAGE_FPS,
                 max_period_s: float = MAX_SCENE_PERIOD_S, relax_after_s: float = RELAX_AFTER_S):
        self.base_period_s, self.slow_fps = base_period_s, slow_fps
        self.max_period_s, self.relax_after_s = max_period_s, relax_after_s
        self.period_s = base_period_s
        self._calm_since_s = -np.inf  # since when no slow report came (or the period last relaxed)
        self._sent_s = -np.inf

    def observe(self, fps: float | None, now_s: float) -> None:
        """The slowest page's frame rate now (None: no page reports one)."""
        if fps is not None and fps < self.slow_fps:
            wanted = self.base_period_s * self.slow_fps / max(fps, 0.5)
            self.period_s = min(self.max_period_s, max(self.period_s, wanted))
            self._calm_since_s = now_s
        elif self.period_s > self.base_period_s and now_s - self._calm_since_s >= self.relax_after_s:
            self.period_s = max(self.base_period_s, self.period_s / 2)
            self._calm_since_s = now_s

    def due(self, now_s: float) -> bool:
        """A moving scene may be sent now."""
        return now_s - self._sent_s >= self.period_s

    def sent(self, now_s: float) -> None:
        self._sent_s = now_s


def box_edges(limits: Limits) -> np.ndarray:
    """(12, 2, 3) line segments of the travel box, mm."""
    lo, hi = limits.lower, limits.upper
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    return np.stack([[corners[a], corners[b]] for a, b in edges])


def die_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The simulated die's icosahedron: vertices (12, 3) in mm, faces (20, 3) vertex indices."""
    import trimesh

    from tactile_studio.rig.sim.tasks.die import DieTask

    mesh = trimesh.creation.icosahedron()  # the simulator's construction, at its size
    return np.asarray(mesh.vertices, dtype=float) * DieTask.circumradius_mm, np.asarray(mesh.faces, dtype=np.int64)


def _mm(v) -> tuple[float, float, float]:
    x, y, z = (float(c) * SCALE for c in v)
    return (x, y, z)


class Stage3D:
    """The machine in the 3D scene; :meth:`update` runs in the render thread."""

    def __init__(self, scene, state: StudioState, initial_camera=None):
        self.state = state
        self.scene = scene
        limits = state.limits
        scene.set_up_direction("+z")
        scene.configure_default_lights(enabled=True, cast_shadow=False)  # see the module's docstring
        self._roots = [  # the top-level nodes, hidden together while the view is paused
            scene.add_grid("/grid", width=30.0, height=30.0, cell_size=1.0, section_size=5.0, position=(0, 0, -0.81)),
            scene.add_box("/base", color=(88, 92, 100), dimensions=_mm((180, 160, 8)), position=_mm((0, 0, -4.05))),
        ]
        self._add_object(state.task)
        # gantry: moves in y; carries the beam and the two posts
        self.gantry = scene.add_frame("/gantry", show_axes=False)
        for side in (-1, 1):
            scene.add_box(f"/gantry/post{side:+d}", color=(150, 155, 165),
                          dimensions=_mm((12, 16, BEAM_Z_MM + 8)),
                          position=_mm((side * POST_X_MM, BEAM_Y_MM, (BEAM_Z_MM + 8) / 2)))
        scene.add_box("/gantry/beam", color=(170, 175, 185), dimensions=_mm((2 * POST_X_MM + 12, 16, 14)),
                      position=_mm((0, BEAM_Y_MM, BEAM_Z_MM)))
        # x carriage: rides the beam; z carriage: slides down to the sensor
        self.xcar = scene.add_frame("/gantry/xcar", show_axes=False)
        scene.add_box("/gantry/xcar/plate", color=(230, 120, 40), dimensions=_mm((34, 8, 40)),
                      position=_mm((0, BEAM_Y_MM - 12, BEAM_Z_MM)))
        self.zcar = scene.add_frame("/gantry/xcar/zcar", show_axes=False)
        scene.add_box("/gantry/xcar/zcar/rail", color=(200, 200, 205), dimensions=_mm((10, 8, 90)),
                      position=_mm((0, BEAM_Y_MM - 18, SENSOR_BODY_MM[2] + 45)))
        scene.add_box("/gantry/xcar/zcar/arm", color=(200, 200, 205), dimensions=_mm((10, 18, 8)),
                      position=_mm((0, BEAM_Y_MM - 27, SENSOR_BODY_MM[2] + 4)))
        scene.add_box("/gantry/xcar/zcar/body", color=(45, 48, 55), dimensions=_mm(SENSOR_BODY_MM),
                      position=_mm((0, 0, 2 + SENSOR_BODY_MM[2] / 2)), opacity=0.45)  # see the object under it
        scene.add_box("/gantry/xcar/zcar/gel", color=(235, 215, 170), dimensions=_mm((*GEL_MM, 2)),
                      position=_mm((0, 0, 1)), opacity=0.6)
        travel = scene.add_line_segments("/travel", box_edges(limits) * SCALE, (40, 160, 255), thickness=0.03)
        # drag target: limited to the travel box; a drag ends in a go-to
        self._dragging = False
        self.gizmo = scene.add_transform_controls(
            "/target", scale=2.0, disable_rotations=True, depth_test=False,
            translation_limits=tuple((lo * SCALE, hi * SCALE) for lo, hi in (limits.x_mm, limits.y_mm, limits.z_mm)),
            position=_mm(state.start_mm if state.start_mm is not None else limits.clip(np.zeros(3))))
        self.gizmo.on_update(self._on_gizmo)
        self._roots += [self.object, self.gantry, travel, self.gizmo]
        self.paused = False
        self.pause_switch = None  # the GUI checkbox, once add_pause_switch() made it
        self._paused_note = None  # the floating note shown instead of the scene
        if initial_camera is not None:
            initial_camera.position = (13.0, -17.0, 10.0)
            initial_camera.look_at = (0.0, 0.0, 3.0)
        self._shown_mm: np.ndarray | None = None  # what the scene shows
        self._object_shown: np.ndarray | None = None  # (7,) position mm, quaternion w x y z
        self._last_mm: np.ndarray | None = None  # the previous sample's
        self._last_object: np.ndarray | None = None
        self.throttle = SceneThrottle()
        self.page_fps: Callable[[], float | None] = lambda: None  # the slowest tab's frame rate (the app sets it)

    def _add_object(self, task: str | None) -> None:
        s = self.scene
        self.object = s.add_frame("/object", show_axes=False)
        look = task_spec(task).view
        if look.kind == "ball":
            self._roots.append(s.add_cylinder("/bowl", radius=30 * SCALE, height=0.6 * SCALE, color=(120, 125, 135),
                                              position=(0, 0, -0.3 * SCALE)))
            s.add_icosphere("/object/ball", radius=3.5 * SCALE, color=look.color, subdivisions=3)
        elif look.kind == "stick":
            s.add_cylinder("/object/cap", radius=6 * SCALE, height=3 * SCALE, color=look.color,
                           position=(0, 0, -1.5 * SCALE))
            s.add_cylinder("/object/shaft", radius=1.6 * SCALE, height=10 * SCALE, color=(90, 90, 96),
                           position=(0, 0, -8 * SCALE))
            self._roots.append(s.add_box("/stick_base", color=(70, 70, 75), dimensions=_mm((24, 24, 4)),
                                         position=_mm((0, 0, 2))))
        elif look.kind == "die":
            vertices, faces = die_mesh()
            # vertices and faces straight to viser: colouring a trimesh object needs scipy,
            # which is not a dependency (it crashed the studio at start-up on sim:die)
            s.add_mesh_simple("/object/die", vertices * SCALE, faces, color=look.color, flat_shading=True)
        elif look.kind != "none":  # an object with no drawing of its own: a marker where it is
            s.add_box("/object/marker", color=look.color, dimensions=_mm((6, 6, 6)), position=_mm((0, 0, -3)))

    def _on_gizmo(self, event) -> None:
        if event.phase == "start":
            self._dragging = True
        elif event.phase == "end":
            self._drag_end()

    def _drag_end(self) -> None:
        self._dragging = False
        target_mm = self.state.limits.clip(np.asarray(self.gizmo.position, dtype=float) / SCALE)
        self.state.post_move_to(target_mm)

    def add_pause_switch(self, gui):
        """The "Pause 3D view" checkbox, in whatever GUI container is open, and the note that
        stands in for the hidden scene (a small floating window over it); returns the checkbox."""
        self.pause_switch = gui.add_checkbox(
            "Pause 3D view", self.paused,
            hint="hide the 3D stage and stop sending it updates: a browser without a GPU draws it in "
                 "software, which slows the live image; the view catches up when resumed")
        self.pause_switch.on_update(lambda _: self.set_paused(bool(self.pause_switch.value)))
        self._paused_note = gui.add_panel(visible=self.paused)
        with self._paused_note.add_tab("3D view paused", "player-pause"):
            gui.add_markdown("The 3D stage is hidden and gets no updates, so the live image has the browser "
                             "to itself. Jogging, goals and jobs work as usual.")
            resume = gui.add_button("Show the 3D view", icon="player-play")
            resume.on_click(lambda _: setattr(self.pause_switch, "value", False))  # its callback resumes
        self._paused_note.float(x=24, y=170, width=300)
        return self.pause_switch

    def set_paused(self, paused: bool) -> None:
        """Hide the scene and stop updating it (True), or show it again at the current pose (False)."""
        paused = bool(paused)
        if paused == self.paused:
            return
        self.paused = paused
        if not paused:  # the next update() re-sends the poses
            self._shown_mm = self._object_shown = None
        for node in self._roots:
            node.visible = not paused
        if self._paused_note is not None:
            self._paused_note.visible = paused

    def update(self, sample: Sample) -> None:
        if self.paused:
            return
        now = time.monotonic()
        pos = None if sample.position_mm is None else np.array(sample.position_mm, dtype=float)
        pose = None
        if sample.object_pos_mm is not None:
            pose = np.concatenate([sample.object_pos_mm, sample.object_quat])
        # Moving: the stage says so, or something changed since the previous sample (the object's
        # pose comes with every few samples only: compared with the last one that had it).
        moving = sample.stage_state == "moving" or _differs(pos, self._last_mm, 1e-6) or _differs(
            pose, self._last_object, 1e-6)
        if moving:  # what a page draws while the scene is still says nothing of what a moving one costs
            self.throttle.observe(self.page_fps(), now)
        self._last_mm = pos if pos is not None else self._last_mm
        self._last_object = pose if pose is not None else self._last_object
        stage_changed = _differs(pos, self._shown_mm, MIN_MOVE_MM)
        object_changed = _differs(pose, self._object_shown, 1e-3)
        if not (stage_changed or object_changed) or (moving and not self.throttle.due(now)):
            return
        self.throttle.sent(now)
        if stage_changed:
            self._shown_mm = pos
            x, y, z = pos
            self.gantry.position = _mm((0, y, 0))
            self.xcar.position = _mm((x, 0, 0))
            self.zcar.position = _mm((0, 0, z))
            if not self._dragging:
                self.gizmo.position = _mm(pos)
        if object_changed:
            self._object_shown = pose
            self.object.position = _mm(sample.object_pos_mm)
            self.object.wxyz = tuple(float(q) for q in sample.object_quat)


def _differs(now, shown, tolerance: float) -> bool:
    """``now`` (None: not in this sample) is new, or moved more than ``tolerance`` from ``shown``."""
    return now is not None and (shown is None or float(np.abs(now - shown).max()) > tolerance)
