"""The simulator's and the benchmark's recorded behaviour, checked so that another CPU's float
rounding passes and a real change fails (tests/test_pins.py).

What is pinned (tests/golden/pins.json, with the versions and the CPU flags it was recorded
with, :mod:`tactile_studio.provenance`; a probe recorded on its own later says its date and CPU in
``recorded_apart``):

- ``ideal``: the ideal level's first two collection episodes per task (:data:`IN_CONTACT`),
  bit for bit (a sha256 over every array). This holds only for the same MuJoCo, NumPy and
  OpenCV on the same instruction set (a new MuJoCo release moved it), so it is checked only
  there and skipped, naming what differs, elsewhere.
- ``rig``: the physics at each level, from the paper's random exploration held in contact
  (collection episodes, seed 0, with :data:`IN_CONTACT`'s z moves).
  On the ``plate`` and ``ideal`` levels, the ball and the stick: the object's path step by step
  (the ball's position in mm, its RMS distance from the pin over 8 episodes of 15 steps; the
  stick's deflection in degrees at every step of 4 episodes) within a tolerance: perturbations
  of a thousand ulps at every physics step move the ball 0.017 mm RMS (0.05 mm at worst) and
  the stick not at all. The die is chaotic: a 1e-15 relative perturbation moves it 0.05-0.8 mm
  within the first move and up to 20 mm by the end (stick-slip on the mat, tips), so no
  horizon keeps its path; it is pinned by statistics over 20 episodes (how many turned a
  face, the median distance it slid and travelled).
  On the ``bench`` level (its gel yields) no path holds: under the same noise the ball's moved
  4-49 tolerances and the stick's 86 (a cap gripped at its stop slips or does not, and swings to
  the other stop; docs/yielding-gel.md). Each task is pinned by statistics over
  :data:`STAT_EPISODES` episodes instead (:func:`stat_probe`): the ball's mean travel per action,
  the stick's median peak deflection, the die's mean number of faces turned up and its mean path.
- ``bench``: the benchmark's outcomes for the paper's centroid baseline on the plate level (the
  bench level's until 2026-12-25; the pipeline is the same on every level), 12 episodes per task: the ball's and the stick's mean final centroid distance (the fixed-step
  servo ends anywhere within about half its step of the goal, so one episode's final distance
  moves by up to 0.13 mm under the same perturbations and the median by up to 26 %: neither
  is pinned), and on the die the number of successes and of runs that turned the die. This
  pin guards the benchmark's pipeline (controller, goals, run protocol, metrics): a servo is
  built to absorb small physics changes (a 20 % friction change moves the ball's and the
  stick's mean by 3-4 %), which is why the physics has pins of its own (``rig``).

The tolerances (:data:`TOLERANCE`) are fixed, each wider than twice the spread that float
noise (:func:`float_noise`: relative 1e-13 noise on every velocity every 10 physics steps)
was measured to cause (the spread saturates: 1e-15 and 1e-9 use the same share of each
tolerance, 0.41-0.52 of the ball's, 0.25-0.5 of the die's counts, so the size of the
rounding difference does not matter, only that the trajectories part), and narrower than what a 20 % change of a friction coefficient does
(tests/test_pins.py runs both). ``record`` measures the noise spread again and refuses to
write pins whose noise would use more than half a tolerance.

    python -m tests.pins record             # after a deliberate upgrade (constraints.txt): re-record
    python -m tests.pins record rig:die:bench   # only these probes (kind:key), the others kept
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from tactile_studio.provenance import describe, differences, environment

PINS = Path(__file__).parent / "golden" / "pins.json"
TASKS = ("ball", "stick", "die")
LEVELS = ("bench", "plate", "ideal")
PATH_LEVELS = ("plate", "ideal")  # pinned by paths (the die by statistics); the bench level by statistics
RIG_EPISODES = {"ball": 8, "stick": 4, "die": 20}
# The bench level's statistics: each over this many episodes (the die's chaotic counts need more).
STAT_EPISODES = {"ball": 24, "stick": 24, "die": 48}
BENCH_EPISODES = 12
BENCH_LEVEL = "plate"  # the benchmark's pins' level
# The physics probes explore in contact: z moves of +-0.5 mm, never above first contact. The
# datasets' protocol lifts off (the stick's and the die's +-6 mm, the ball's 0.5 mm ceiling),
# and what a lift releases is chaotic under float noise: a released ball's roll back in the
# bowl moved its pinned path 11.7 tolerances, the die's median slide 0.78 of one.
IN_CONTACT = {"action_z_mm": 0.5, "ceiling_mm": 0.0}

# name -> (tolerance, how it compares): "abs" a per-element absolute bound, "rel" a fraction of
# the pin, "rms" the root mean square over episodes and steps of the distance between points.
TOLERANCE = {
    # float noise: RMS 0.015-0.017 mm (the worst step 0.05 mm) in the depth band's exploration, 0.022
    # in IN_CONTACT's (pressed up to first contact, not 0.15 mm past it: lighter presses slip more);
    # the gel's rolling friction +20 %: RMS 0.078 mm. (Its sliding friction -20 % or the bowl's
    # +-20 %: 0.025-0.03 mm, hardly more than noise: a ball that rolls without slipping goes where
    # the geometry sends it.)
    "ball_path_mm": (0.05, "rms"),
    "stick_path_deg": (0.5, "abs"),  # float noise: 0; the cap's friction 1.2 -> 1.0: 8 degrees
    # of 20 episodes; float noise: +-2; the mat's friction 0.6 -> 0.72: +6 (in the depth band's
    # exploration 0.6 -> 0.5 gave +6; in IN_CONTACT's +4, and 0.72 moves the slide and path pins too)
    "die_turned": (4, "abs"),
    "die_median_slide_mm": (3.0, "abs"),  # float noise: 1.2 mm; the gel's friction 0.8 -> 0.6: -6.3 mm
    "die_median_path_mm": (0.2, "rel"),  # float noise: 10 %; the mat's friction 0.6 -> 0.7: -31 %
    # The bench level (its gel yields), over STAT_EPISODES (measured 2026-12-25, four realisations of
    # the noise against the base; each change of 20 % through BenchEffects):
    # the ball's mean xy travel per action: noise 1.1 %; the gel's modulus 0.1 -> 0.12 MPa: -6.0 %,
    # its rolling friction +20 %: -3.2 %, its sliding friction -20 %: -0.3 %.
    "ball_mean_step_mm": (0.03, "rel"),
    # the stick's median over episodes of its largest deflection: noise 0.2 %; the cap's friction
    # 1.2 -> 1.0: -2.3 %; the gel's modulus +20 %: -0.3 % (the cap is at its stop 72 % of the steps).
    "stick_median_peak_deg": (0.01, "rel"),
    # the die (48 episodes; every one turns a face): faces turned up per episode, 4.69 on average:
    # noise 3.1 %, its mat's friction +20 % -5.8 %; its path, 32.7 mm: noise 5.0 %, the gel's modulus
    # +20 % -3.9 %. No 20 % change moves them past twice the noise (the die is that chaotic); the
    # plate's gel instead of the yielding one does (tests/test_pins.py).
    "die_mean_faces": (0.07, "rel"),
    "die_mean_path_mm": (0.12, "rel"),
    "bench_mean_l2_mm": (0.15, "rel"),  # float noise: <= 2.4 %; the centroid step x0.8: +46-72 %
    "bench_successes": (2, "abs"),
    "bench_turned": (3, "abs"),
}


# ----------------------------------------------------------------------------- float noise
@contextlib.contextmanager
def float_noise(relative: float = 1e-13, seed: int = 0):
    """Emulate another CPU's or library's rounding: every 10 physics steps, every velocity of
    every simulated world is multiplied by (1 + N(0, ``relative``)). Rounding differs by about
    1e-16 per operation; 1e-13 is a thousand times that, applied everywhere."""
    from tactile_studio.rig.sim import world

    original = world.SimWorld._after_steps
    rng = np.random.default_rng(seed)

    def noisy(self, n_steps: int) -> None:
        self.data.qvel[:] *= 1.0 + rng.normal(0.0, relative, self.data.qvel.shape)
        original(self, n_steps)

    world.SimWorld._after_steps = noisy
    try:
        yield
    finally:
        world.SimWorld._after_steps = original


# ----------------------------------------------------------------------------- probes
def _open(task: str, level: str, effects=None):
    from tactile_studio.rig.sim.rig import open_sim_rig

    return open_sim_rig(task, level=level, seed=0, effects=effects)


def _episodes(task: str, level: str, n: int, effects=None, save_native: bool = False) -> list:
    from tactile_studio.data.collect import CollectConfig, collect_episode, episode_rng

    with _open(task, level, effects) as rig:
        cfg = CollectConfig(episodes=n, save_native=save_native, **IN_CONTACT)
        return [collect_episode(rig, cfg, episode_rng(0, i)) for i in range(n)]


def ideal_digests(task: str) -> list[str]:
    """sha256 (first 32 hex digits) over every array of the ideal level's episodes 0 and 1."""
    out = []
    for episode in _episodes(task, "ideal", 2, save_native=True):
        h = hashlib.sha256()
        for key, value in sorted(episode.arrays().items()):
            h.update(key.encode())
            h.update(np.ascontiguousarray(value).tobytes())
        out.append(h.hexdigest()[:32])
    return out


def rig_probe(task: str, level: str, effects=None) -> dict:
    """What :data:`TOLERANCE` compares of the physics (module docstring)."""
    if level not in PATH_LEVELS:
        return stat_probe(task, level, effects)
    episodes = _episodes(task, level, RIG_EPISODES[task], effects)
    if task == "ball":
        return {"ball_path_mm": [e.optional["truth_object_pos"].round(5).tolist() for e in episodes]}
    if task == "stick":
        return {"stick_path_deg": [e.optional["truth_stick_deg"].round(5).tolist() for e in episodes]}
    pos = [e.optional["truth_object_pos"][:, :2].astype(float) for e in episodes]
    faces = [e.optional["truth_die_face"] for e in episodes]
    return {"die_turned": int(sum(bool((f != f[0]).any()) for f in faces)),
            "die_median_slide_mm": round(float(np.median([np.linalg.norm(p[-1] - p[0]) for p in pos])), 4),
            "die_median_path_mm": round(float(np.median([np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
                                                         for p in pos])), 4)}


def stat_probe(task: str, level: str = "bench", effects=None) -> dict:
    """The bench level's physics as statistics over :data:`STAT_EPISODES` episodes (module docstring)."""
    episodes = _episodes(task, level, STAT_EPISODES[task], effects)
    if task == "ball":
        xy = np.stack([e.optional["truth_object_pos"][:, :2].astype(float) for e in episodes])
        return {"ball_mean_step_mm": round(float(np.linalg.norm(np.diff(xy, axis=1), axis=2).mean()), 5)}
    if task == "stick":
        peak = [np.linalg.norm(e.optional["truth_stick_deg"].astype(float), axis=1).max() for e in episodes]
        return {"stick_median_peak_deg": round(float(np.median(peak)), 5)}
    xy = [e.optional["truth_object_pos"][:, :2].astype(float) for e in episodes]
    return {"die_mean_faces": round(float(np.mean([len(set(e.optional["truth_die_face"].tolist())) for e in episodes])), 5),
            "die_mean_path_mm": round(float(np.mean([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in xy])), 4)}


def bench_probe(task: str, effects=None, centroid_scale: float = 1.0) -> dict:
    """The centroid baseline's outcomes on :data:`BENCH_EPISODES` benchmark episodes (plate level);
    ``effects``: other physics, ``centroid_scale``: the tuned step scaled (for the tests)."""
    from tactile_studio.bench.table1 import BenchConfig
    from tactile_studio.bench.trials import run_trial
    from tactile_studio.control.registry import centroid_config

    tuned = centroid_config("centroid", task, BENCH_LEVEL)
    cfg = BenchConfig(task=task, level=BENCH_LEVEL, episodes=BENCH_EPISODES, seed=0, controllers=("centroid",),
                      save_runs=False, centroid_step_mm=tuned.sign * tuned.step_mm * centroid_scale)
    with _open(task, BENCH_LEVEL, effects) as rig:
        start_face = rig.ground_truth().die_top_face  # every reset starts the die on this face
        entries = [run_trial(rig, cfg, None, i, None).entries["centroid"] for i in range(BENCH_EPISODES)]
    l2 = np.array([np.inf if e["l2_mm"] is None else e["l2_mm"] for e in entries])
    out = {"l2_mm": [round(float(x), 5) for x in l2]}  # per episode, for reading only (not compared)
    if task == "die":  # its final distance is chaotic (module docstring): count outcomes instead
        out["bench_successes"] = int(sum(bool(e["success"]) for e in entries))
        out["bench_turned"] = int(sum(e["final_face"] != start_face for e in entries))
    else:
        out["bench_mean_l2_mm"] = round(float(np.mean(l2)), 5)
    return out


# ----------------------------------------------------------------------------- comparing
def violations(got: dict, pinned: dict) -> list[str]:
    """Each pinned quantity outside its :data:`TOLERANCE` of the pin, one line each (empty: all hold)."""
    out = []
    for key, want in pinned.items():
        if key not in TOLERANCE:
            continue
        tol, how = TOLERANCE[key]
        a, b = np.asarray(got[key], dtype=float), np.asarray(want, dtype=float)
        if a.shape != b.shape:
            out.append(f"{key}: shape {a.shape}, pinned {b.shape}")
            continue
        if how == "rms":
            rms = _rms(a, b)
            if not rms <= tol:
                out.append(f"{key}: RMS distance {rms:.4g} from the pin (tolerance {tol:g})")
            continue
        bound = tol if how == "abs" else tol * np.abs(b)
        worst = np.abs(a - b) - bound
        if (worst > 0).any() or not np.isfinite(a).all():
            i = np.unravel_index(int(np.nanargmax(np.where(np.isfinite(worst), worst, np.inf))), a.shape)
            where = f" at {tuple(int(j) for j in i)}" if a.ndim else ""
            out.append(f"{key}{where}: {a[i]:.4g}, pinned {b[i]:.4g} (tolerance {tol:g}{' x pin' if how == 'rel' else ''})")
    return out


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    """RMS over all but the last axis of the distance along the last (points: episodes x steps x xyz)."""
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))


def noise_use(base: dict, noisy: dict) -> dict[str, float]:
    """How much of each tolerance float noise used: max |noisy - base| / tolerance."""
    out = {}
    for key in base:
        if key in TOLERANCE:
            tol, how = TOLERANCE[key]
            a, b = np.asarray(noisy[key], dtype=float), np.asarray(base[key], dtype=float)
            if how == "rms":
                out[key] = _rms(a, b) / tol
                continue
            bound = tol if how == "abs" else tol * np.maximum(np.abs(b), 1e-12)
            out[key] = float(np.max(np.abs(a - b) / bound))
    return out


def load() -> dict:
    return json.loads(PINS.read_text())


# ----------------------------------------------------------------------------- recording
def record(noise_seeds: int = 3, only: tuple[str, ...] = (), old: dict | None = None) -> dict:
    """Measure every pin (``only``: these probes, ``kind:key``, the rest kept from ``old``) and its
    float-noise spread; refuse if noise uses over half a tolerance."""
    probes = [("rig", f"{t}:{lv}", lambda t=t, lv=lv: rig_probe(t, lv)) for t in TASKS for lv in LEVELS]
    probes += [("bench", t, lambda t=t: bench_probe(t)) for t in TASKS]
    if only:
        unknown = set(only) - {f"{kind}:{key}" for kind, key, _ in probes}
        if unknown:
            raise SystemExit(f"no such probe: {', '.join(sorted(unknown))}; probes are kind:key, e.g. rig:die:bench or bench:ball")
        # The tolerant pins hold on any instruction set, not across versions (a MuJoCo release moves them).
        moved = [] if old is None else [d for d in differences(old["environment"], environment())
                                        if not d.startswith("SIMD flags")]
        if old is None or moved:
            raise SystemExit("recording some probes keeps the others, so it needs pins recorded with these very "
                             f"versions ({'; '.join(moved) or 'no pins yet'}); record them all instead")
        pins = json.loads(json.dumps(old))
        probes = [p for p in probes if f"{p[0]}:{p[1]}" in only]
        for kind, key, _ in probes:  # what each was recorded on, where not the file's environment
            pins.setdefault("recorded_apart", {})[f"{kind}:{key}"] = f"{dt.date.today().isoformat()}: {describe()}"
    else:
        pins = {"recorded": dt.date.today().isoformat(), "environment": environment(),
                "ideal": {t: ideal_digests(t) for t in TASKS}, "rig": {}, "bench": {}, "noise_use": {}}
    worst = []
    for kind, key, probe in probes:
        base = probe()
        pins[kind][key] = base
        use: dict[str, float] = {}
        for seed in range(noise_seeds):
            with float_noise(seed=seed):
                for k, v in noise_use(base, probe()).items():
                    use[k] = max(use.get(k, 0.0), v)
        use = {k: round(v, 3) for k, v in use.items()}
        pins["noise_use"][f"{kind}:{key}"] = use
        worst += [f"{kind} {key} {k}: {v:.2f}" for k, v in use.items() if v > 0.5]
        print(f"{kind:5} {key:12} {json.dumps({k: v for k, v in base.items() if k in TOLERANCE})[:160]}  "
              f"noise uses {use}", flush=True)
    if worst:
        raise SystemExit("float noise uses over half a tolerance (widen it with a reason, or find why the "
                         "simulator got more sensitive): " + "; ".join(worst))
    return pins


def main(argv: list[str]) -> int:
    if not argv or argv[0] != "record":
        print(__doc__)
        return 2
    old = load() if PINS.exists() else None
    pins = record(only=tuple(argv[1:]), old=old)
    if old is not None:
        for kind in ("rig", "bench"):
            for key, values in pins[kind].items():
                for line in violations(values, old[kind].get(key, values)):
                    print(f"moved: {kind} {key} {line}")
        for task, digests in pins["ideal"].items():
            if digests != old["ideal"].get(task):
                print(f"moved: the ideal level's {task} episodes are no longer bit for bit the same")
    PINS.write_text(json.dumps(pins, indent=1) + "\n")
    print(f"wrote {PINS}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
