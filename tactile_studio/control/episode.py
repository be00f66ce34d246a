"""Run any controller on any rig for N steps: the one runner of the CLI, the benchmark and the studio.

A run (the authors: 20 steps) starts as data collection does: reset (simulator), go to
the start pose with a small random offset, press until contact, press a random depth
further. Each step the controller sees the frame and the action really executed; its
answer is clipped to the task's action bounds, to the travel box, and to the z window
around first contact (a ceiling above it, where the finger is off the object, and a floor below it), and sent
through the contact guard: a run may lift off and press again. These are the same rules as
:mod:`tactile_studio.data.collect`: both configs are a
:class:`~tactile_studio.rig.contact.ContactProtocol`. The record says where the run started
(:func:`~tactile_studio.control.records.start_metrics`: its distance to the goal at the first
observation, by the final metric's own formula) and how often the travel box held an action
(:func:`~tactile_studio.control.records.edge_held`), so runs can be compared fairly.

Cancel, STOP and failures are handled here, so the CLI's Ctrl-C and the studio's Cancel behave
the same: every move first checks the cancel event, a cancelled run lifts the sensor and
returns the steps so far; a run that fails lifts too (never after a STOP) and returns the steps
so far marked ``failed``. The record is a :class:`~tactile_studio.control.records.RunRecord`
(:mod:`tactile_studio.control.records` writes and reads run directories).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from tactile_studio.control import Controller, ControlStep, Observation
from tactile_studio.control.records import RunRecord, edge_held, final_metrics, start_metrics, truth_dict
from tactile_studio.errors import ConfigError, StageAlarmError, TactileStudioError
from tactile_studio.rig.base import MODEL_SIZE, Rig, lift, lift_after_failure
from tactile_studio.rig.contact import ContactProtocol, ZWindow, guarded_stage, in_contact, press_to_contact
from tactile_studio.rig.images import to_model_image

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunConfig(ContactProtocol):
    """How a run starts and which limits every action obeys: the contact protocol of data
    collection (the same settings, :class:`~tactile_studio.rig.contact.ContactProtocol`) and
    the run's own."""

    steps: int = 20  # control steps per run (the authors: 20)
    save_native: bool = False  # also keep the native frames (25x the disk)

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ConfigError(f"RunConfig.steps must be a positive integer, got {self.steps!r}")


class RunCancelled(TactileStudioError):
    """The run was cancelled, or its stage stopped, before its first step: there is nothing to record."""


class _Cancelled(Exception):
    """A move was refused because the run's cancel event is set (caught by :func:`run_episode`)."""


class _CancellableStage:
    """The guarded stage as a run moves it: every move first checks the run's cancel event.

    Everything but the moves is the guarded stage's own (position, limits, state...).
    """

    def __init__(self, stage, cancel: threading.Event):
        self._stage, self._cancel = stage, cancel

    def __getattr__(self, name):
        return getattr(self._stage, name)

    def _check(self) -> None:
        if self._cancel.is_set():
            raise _Cancelled

    def move_to(self, x: float, y: float, z: float) -> None:
        self._check()
        self._stage.move_to(x, y, z)

    def move_by(self, dx: float, dy: float, dz: float) -> None:
        self._check()
        self._stage.move_by(dx, dy, dz)

    def move_to_watched(self, x: float, y: float, z: float, **kwargs) -> bool:
        self._check()
        return self._stage.move_to_watched(x, y, z, **kwargs)

    def move_to_holding_depth(self, x: float, y: float, z: float) -> np.ndarray:
        self._check()
        return self._stage.move_to_holding_depth(x, y, z)


class RigSession:
    """A rig with its guard and contact test, for one run or one goal capture.

    With ``cancel``, every move of the session first checks it (a set event refuses the move).
    """

    def __init__(self, rig: Rig, cfg: RunConfig, *, cancel: threading.Event | None = None):
        cfg = cfg.for_task(rig.task)
        self.rig, self.cfg = rig, cfg
        self._guarded = guarded_stage(rig, cfg)
        cfg.check_travel(self._guarded.limits.z_mm)  # a z bound or window the box cannot hold: before anything moves
        self.stage = self._guarded if cancel is None else _CancellableStage(self._guarded, cancel)
        self.background = rig.sensor.background()
        self.commanded = np.asarray(self.stage.position_mm, dtype=float)
        self.window: ZWindow | None = None
        self.edge_clip_mm = np.zeros(3)  # (3,) mm the travel box cut off the last move's target

    def in_contact(self, frame: np.ndarray | None = None) -> bool:
        return in_contact(self.rig, self.background, self.cfg, frame)

    def start(self, rng: np.random.Generator) -> None:
        """Reset (simulator), go to the start pose plus jitter, press until contact and deeper."""
        cfg, rig, limits = self.cfg, self.rig, self.stage.limits
        if self.stage.state == "locked":  # a simulator's reset would unlock it: never after a STOP
            raise StageAlarmError("the stage is stopped: unlock it before starting a run")
        if rig.is_simulated:
            rig.reset(rng)
        self.window = None
        self.background = rig.sensor.background()
        start = rig.start_mm if rig.start_mm is not None else np.asarray(self.stage.position_mm, dtype=float)
        jitter = rng.uniform(-cfg.start_jitter_mm, cfg.start_jitter_mm, size=2)
        self.stage.move_to(*limits.clip(start + np.array([*jitter, 0.0])))
        self._press(rng)

    def reposition(self, offset_xy_mm, rng: np.random.Generator) -> None:
        """Lift off, move by ``offset_xy_mm`` above the object, press until contact and deeper
        (how a stick is deflected another way: the paper's Fig. 3)."""
        self.lift()
        here = np.asarray(self.stage.position_mm, dtype=float)
        self.stage.move_to(*self.stage.limits.clip(here + np.array([*offset_xy_mm, 0.0])))
        self._press(rng)

    def _press(self, rng: np.random.Generator) -> None:
        cfg, limits = self.cfg, self.stage.limits
        z_contact = press_to_contact(self.stage, self.in_contact, cfg)
        if self.window is None:  # the window stays at the run's first contact (a reposition presses again)
            self.window = ZWindow(z_contact, cfg, limits.z_mm)
        # As data collection presses (data/collect.py), not through move()'s per-step action
        # bound: a press of up to 1 mm clipped to the 0.5 mm z bound started every run shallower
        # than the data the models learned from.
        target = np.asarray(self.stage.position_mm, dtype=float).copy()
        target[2] = self.window.clip(z_contact - rng.uniform(*cfg.press_depth_mm))
        self.stage.move_to_holding_depth(*limits.clip(target))
        self.commanded = np.asarray(self.stage.position_mm, dtype=float)

    def move(self, action_mm) -> np.ndarray:
        """Clip ``action_mm`` to the bounds, the box and the z window, move; returns the executed action."""
        if self.window is None:
            raise ConfigError("start() the session before moving it")
        action = np.clip(np.asarray(action_mm, dtype=float).reshape(3), -self.cfg.bounds_mm, self.cfg.bounds_mm)
        wanted = self.commanded + action
        target = self.stage.limits.clip(wanted)
        self.edge_clip_mm = wanted - target  # what the travel box cut off this action (records.edge_held)
        target[2] = self.window.clip(target[2])
        target = self.stage.move_to_holding_depth(*target)  # the guard may refuse the downward part
        executed = target - self.commanded
        self.commanded = target
        return executed

    def lift(self) -> None:
        self.commanded = lift(self.stage, None if self.rig.start_mm is None else self.rig.start_mm[2])

    def lift_after_stop(self) -> np.ndarray | None:
        """Lift off after a cancelled or failed run, as :meth:`lift` but never refused by the cancel
        and never after a STOP or an alarm (a locked stage stays where it is); returns where the
        stage ended, None if it could not move (the reason is logged)."""
        return lift_after_failure(self._guarded, None if self.rig.start_mm is None else self.rig.start_mm[2])


Progress = Callable[[int, ControlStep, np.ndarray], None]  # (step, answer, frame before it)


class _PlanningAhead:
    """``with`` block: ``plan_ahead(action, arrived)`` runs in a worker thread while the block
    moves the stage and reads the frame; leaving the block sets ``arrived`` and waits for the
    worker (which stops before its next slice of plans). A worker that fails is logged and forgotten:
    the next step then plans from the real frame alone."""

    def __init__(self, plan_ahead, action_mm, bounds_mm):
        self._plan_ahead, self._worker = plan_ahead, None
        self._action = np.clip(np.asarray(action_mm, dtype=float).reshape(3), -bounds_mm, bounds_mm)
        self.arrived = threading.Event()

    def _run(self) -> None:
        try:
            self._plan_ahead(self._action, self.arrived)
        except Exception:  # noqa: BLE001 - a failed speculation costs only its time
            log.warning("planning ahead failed; the next step plans from the real frame", exc_info=True)

    def __enter__(self) -> _PlanningAhead:
        if self._plan_ahead is not None:
            self._worker = threading.Thread(target=self._run, name="plan-ahead", daemon=True)
            self._worker.start()
        return self

    def __exit__(self, *exc) -> None:
        self.arrived.set()
        if self._worker is not None:
            self._worker.join()


def run_episode(rig: Rig, controller: Controller, goal: np.ndarray, *, config: RunConfig | None = None,
                rng: np.random.Generator, goal_truth: dict | None = None, progress: Progress | None = None,
                cancel: threading.Event | None = None, lift: bool = True,
                pipelined: bool | None = None) -> RunRecord:
    """Start the rig, then let ``controller`` act for ``config.steps`` steps toward ``goal``.

    Args:
        rig: any rig; a simulated one is reset from ``rng`` and scored with its ground truth.
        controller: a :class:`~tactile_studio.control.Controller`.
        goal: RGB uint8 (H, W, 3) goal image (native or model size).
        config: the run protocol.
        rng: seeds the reset, the start jitter and the press depth (not the controller).
        goal_truth: :func:`truth_dict` of the goal, where known (the benchmark's goals).
        progress: called after each step with the step index, the answer and the frame.
        cancel: set it to stop: every move checks it first, so no move starts once it is set
            (the controller's answer in flight is dropped); the sensor is lifted (unless the
            stage is stopped) and the record of the steps so far says ``cancelled``.
        lift: lift the sensor off after the final frame.
        pipelined: while each action executes, let the controller plan the next step from its
            prediction of the coming frame (``controller.plan_ahead``, in a worker thread); the
            next step corrects that plan with the real frame as soon as it arrives. None: where
            moves take wall-clock time (``rig.moves_take_time``: hardware, the studio's simulator);
            a controller without ``plan_ahead`` runs unpipelined.

    A STOP (the stage locked) or an alarm during a step ends the run there too: the record
    says ``stopped`` and why, and the stage is left where it stopped. Any other error during a
    step (the controller or its model raised, the port was lost...) ends the run with the steps
    so far: the sensor is lifted first where the stage can still move, and the record says
    ``failed`` and why (the caller writes it and reports the failure).

    Raises:
        RunCancelled: cancelled, or the stage stopped, before the first step (the sensor is
            lifted where it can be).
    """
    cfg = config or RunConfig()
    session = RigSession(rig, cfg, cancel=cancel)
    frames, natives, positions, truths, forces = [], [], [], [], []
    executed_all, commanded_all, answers, edge_clips, timings = [], [], [], [], []

    def observe() -> np.ndarray:  # all or nothing: a failure part-way leaves the lists as they were
        frame = rig.sensor.read()
        position = np.asarray(session.stage.position_mm, dtype=np.float32)
        truth, force = truth_dict(rig.ground_truth()), rig.force_n()
        frames.append(to_model_image(frame, MODEL_SIZE))
        if cfg.save_native:
            natives.append(frame)
        positions.append(position)
        truths.append(truth)
        forces.append(np.nan if force is None else force)
        return frame

    try:
        session.start(rng)
        controller.reset(goal, session.background)
        t_start = time.perf_counter()
        frame = observe()
    except Exception as exc:  # before the first step: nothing to record; lift first (never after a STOP)
        if isinstance(exc, StageAlarmError) and (session.stage.state == "locked"
                                                 or (cancel is not None and cancel.is_set())):
            raise RunCancelled(f"stopped before the run started: {exc}") from None
        session.lift_after_stop()
        if isinstance(exc, _Cancelled):
            raise RunCancelled("cancelled before the run started") from None
        raise
    if pipelined is None:
        pipelined = rig.moves_take_time
    plan_ahead = getattr(controller, "plan_ahead", None) if pipelined else None
    executed, cancelled, stopped, failed = None, False, None, None
    for step in range(cfg.steps):
        if cancel is not None and cancel.is_set():
            cancelled = True
            break
        try:
            t_step = time.perf_counter()
            answer = controller.act(Observation(frame=frame, executed_mm=executed, position_mm=positions[-1],
                                                step=step))
            t_move = time.perf_counter()
            last = step == cfg.steps - 1  # nothing to plan after the last step
            with _PlanningAhead(None if last else plan_ahead, answer.action_mm, session.cfg.bounds_mm):
                executed = session.move(answer.action_mm)
                before, frame = frame, observe()
                move_s = time.perf_counter() - t_move
            step_s = time.perf_counter() - t_step
        except _Cancelled:  # cancelled while the controller was deciding: its answer is dropped
            cancelled = True
            break
        except StageAlarmError as exc:  # STOP, an alarm, a hold: the stage ended the run
            stopped = str(exc)
            break
        except Exception as exc:  # the controller, the model, a lost port...: keep the steps so far
            failed = f"{type(exc).__name__}: {exc}"
            log.warning("the run failed at step %d: %s", step, failed)
            break
        commanded_all.append(np.asarray(answer.action_mm, dtype=np.float32).reshape(3))
        executed_all.append(executed.astype(np.float32))
        edge_clips.append(np.asarray(session.edge_clip_mm, dtype=np.float32))
        timings.append((move_s, step_s))
        answers.append(answer)
        if progress is not None:
            progress(step, answer, before)
    final_truth = truths[-1]
    end_mm = None
    if cancelled or failed is not None:  # lift before reporting, unless the stage is stopped
        end_mm = session.lift_after_stop()
    elif lift and stopped is None:
        session.lift()
        end_mm = np.asarray(session.stage.position_mm, dtype=float)
    arrays = _arrays(frames, natives, positions, truths, forces, executed_all, commanded_all, answers)
    arrays["edge_clip_mm"] = np.asarray(edge_clips, dtype=np.float32).reshape(len(answers), 3)
    arrays["move_s"], arrays["step_s"] = np.asarray(timings, dtype=np.float64).reshape(len(answers), 2).T.copy()
    goal_model = to_model_image(np.asarray(goal), MODEL_SIZE)
    metrics = final_metrics(goal, frames[-1], goal_truth, final_truth)
    metrics["start"] = start_metrics(goal, frames[0], goal_truth, truths[0], positions[0])
    metrics["edge_held"] = edge_held(arrays["edge_clip_mm"])
    replan = arrays["replan_s"][arrays["planned"]] if arrays["planned"].any() else arrays["replan_s"]
    info = {"run_s": time.perf_counter() - t_start, "cancelled": cancelled, "config": asdict(cfg),
            "replan_s_median": float(np.median(replan)) if replan.size else None,
            "pipelined": plan_ahead is not None}
    if stopped is not None:
        info["stopped"] = stopped
    if failed is not None:
        info["failed"] = failed
    if end_mm is not None:
        info["end_position_mm"] = [float(v) for v in end_mm]
    limits = session.stage.limits
    info["travel_mm"] = {"x": list(limits.x_mm), "y": list(limits.y_mm), "z": list(limits.z_mm)}
    return RunRecord(controller=controller.name, rig=rig.spec, task=rig.task, goal=np.asarray(goal),
                     goal_model=goal_model, arrays=arrays, goal_truth=goal_truth, metrics=metrics, info=info)


def _arrays(frames, natives, positions, truths, forces, executed, commanded, answers) -> dict[str, np.ndarray]:
    n = len(answers)
    out = {
        "frames": np.stack(frames),
        "positions_mm": np.stack(positions).astype(np.float32),
        "actions_mm": np.asarray(executed, dtype=np.float32).reshape(n, 3),
        "commanded_mm": np.asarray(commanded, dtype=np.float32).reshape(n, 3),
        "costs": np.array([np.nan if a.cost is None else a.cost for a in answers], dtype=np.float64),
        "replan_s": np.array([a.replan_s for a in answers], dtype=np.float64),
        "planned": np.array([a.plan_mm is not None for a in answers], dtype=bool),
        "force_n": np.asarray(forces, dtype=np.float32),
        "truth_centroid_mm": np.array([[np.nan, np.nan] if t is None or t["centroid_mm"] is None else t["centroid_mm"]
                                       for t in truths], dtype=np.float32),
    }
    if natives:
        out["native"] = np.stack(natives)
    if truths and truths[0] is not None and truths[0]["die_top_face"] is not None:
        out["truth_die_face"] = np.array([t["die_top_face"] for t in truths], dtype=np.int16)
    shaped = [a for a in answers if a.plan_mm is not None and a.predicted is not None]
    if shaped:
        plan_shape, pred_shape = shaped[0].plan_mm.shape, shaped[0].predicted.shape
        plans = np.full((n, *plan_shape), np.nan, dtype=np.float32)
        preds = np.zeros((n, *pred_shape), dtype=np.uint8)
        for i, a in enumerate(answers):
            if a.plan_mm is not None and a.predicted is not None:
                plans[i], preds[i] = a.plan_mm, a.predicted
        out["plans_mm"], out["predictions"] = plans, preds
    return out

