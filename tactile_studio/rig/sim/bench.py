"""The simulated rig's levels, and every effect of the realistic *bench* level in one place.

``ideal``: the rig as it was built first: grippy contacts, a perfectly elastic gel, an exact
stage and a clean camera. Kept bit for bit with the locked versions on one instruction set
(``tests/test_pins.py`` pins its episodes).

``bench`` (the default): what the paper's real bench has and the ideal rig lacks, its gel a
compliant layer that yields (an elastic foundation, ``rig/sim/gel_bed.py``). Each parameter
below carries its value's physical source. They were fixed from those sources before any
controller ran on this level, and are never tuned against the controllers; a change here must
cite a better source, not a better benchmark score.

``plate``: the bench level as it was until 2026-12-25, its gel a rigid plate on one spring
(every other effect the bench level's). Kept for the datasets and the comparisons made on it;
it runs with the bench level's bundled models.

A level is chosen by the rig spec: ``sim:ball`` (bench), ``sim:ball:bench``,
``sim:ball:ideal``; in a ``rig.toml``, ``level = "ideal"`` next to ``task``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from tactile_studio.errors import RigSpecError

LEVELS = ("bench", "ideal", "plate")
DEFAULT_LEVEL = "bench"
# Names a level had before, and what became of it.
FORMER_LEVELS = {"yielding": "the yielding level became the bench level on 2026-12-25 (the bench level's gel "
                             "yields): use bench; the rigid plate the bench level had before is the plate level"}


def level_problem(level) -> str | None:
    """What is wrong with ``level`` as a simulator level (None: it is one of :data:`LEVELS`)."""
    if level in LEVELS:
        return None
    former = FORMER_LEVELS.get(level) if isinstance(level, str) else None
    return (f"unknown simulator level {level!r}; valid levels are {', '.join(LEVELS)} (e.g. sim:ball:{LEVELS[0]})"
            + (f"; {former}" if former else ""))


def check_level(level: str) -> str:
    """``level`` if it is one of :data:`LEVELS`, else a :class:`RigSpecError` naming them."""
    if problem := level_problem(level):
        raise RigSpecError(problem)
    return level


@dataclass(frozen=True)
class StickBench:
    """A real thumbstick: a flat-topped rubber cap, dragged by a pressed gel until it slips."""

    # Thumbstick caps are flat or concave, rubber-topped, with a textured grip (every game
    # pad's); the ideal rig's dome lets the gel roll over the cap, so its imprint slides.
    flat_cap: bool = True
    # Rubber (TPE) on silicone: a static friction coefficient of about 1.0-1.5 (the issue's
    # figure; elastomer-on-elastomer tables give 1-2). The middle of that range.
    cap_friction: float = 1.2


@dataclass(frozen=True)
class BallBench:
    """A 7 mm steel bearing between a silicone gel and a printed bowl: it can slip and roll away."""

    # Steel on silicone rubber, dry: 0.5-0.8 in friction tables (rubber on steel); the
    # gel's coating is a matte silicone paint, at the low end.
    gel_friction: float = 0.5
    # Steel on PLA (a 3D-printed bowl): 0.2-0.3 (published pin-on-disc figures for PLA
    # against steel: 0.25-0.35; smooth print, lower).
    bowl_friction: float = 0.25
    # Rolling resistance on the gel: a hard ball rolling on a viscoelastic layer loses a
    # fraction alpha of the work of deforming it (Tabor's hysteresis theory: a rolling
    # friction coefficient of about (3/16) alpha a / R). Pressed 0.5 mm into the gel, the
    # contact's half-width a = sqrt(2 R d) = 1.9 mm, so a / R = 0.53; with alpha = 0.3 (the
    # gel's relaxing fraction below) the coefficient is 0.03, a lever arm of 0.1 mm. MuJoCo's
    # rolling friction is that arm, in metres; on the bowl (hard on hard) it is negligible.
    gel_rolling_arm_m: float = 1e-4


@dataclass(frozen=True)
class DieBench:
    """A resin d20 (18 mm): its mass, friction and bounce on the gel and the table."""

    density_kg_m3: float = 1180.0  # cast PMMA/polyester resin: 1.18-1.20 g/cm3 (material datasheets): 2.2 g
    gel_friction: float = 0.8  # hard plastic on silicone rubber: 0.6-1.0 (friction tables)
    # The die lies on a dice mat (neoprene rubber, as dice trays and the paper's reset rig
    # suggest; the paper does not name the surface): plastic on rubber 0.5-0.8 in friction
    # tables. A bare laminate desk (0.3-0.4) was considered first: on it the die slides instead
    # of tipping, and no random exploration episode of 20 turned a face, where the paper's
    # random data rolled its die (it learned the task from them).
    table_friction: float = 0.6
    # No bounce: resin on a desk has a restitution of about 0.5, but MuJoCo's soft contacts at
    # this 2 ms step cannot be both as stiff as resin and that lively (a 4 ms time constant
    # with a damping ratio of 0.22 diverges; 8 ms lets a 4 mm drop sink 2 mm into the table).
    # The tasks press and drag at under 50 mm/s, where a bounce does not show.


@dataclass(frozen=True)
class GelBench:
    """The elastomer is viscoelastic, and shears before it slips."""

    # Soft silicones (Sylgard 184 at low cure, Ecoflex, XP-565 used in GelSights) relax by
    # roughly 20-40 % of their instantaneous modulus, with time constants from tenths of a
    # second to seconds (stress-relaxation tests of soft silicones). 30 % over 0.5 s.
    relaxed_fraction: float = 0.3  # part of the stiffness that relaxes (standard linear solid)
    relaxation_s: float = 0.5  # its time constant; the imprint fades and creeps with it
    # Shear modulus of a GelSight gel: Shore 00-20..A-10 silicone, G ~ 0.05-0.15 MPa; gel
    # thickness about 2 mm (GelSight Mini: 2-3 mm elastomer on its acrylic window).
    shear_modulus_mpa: float = 0.1
    thickness_mm: float = 2.0
    max_shear_mm: float = 1.0  # the surface cannot shear further than about half its thickness
    # Whether the layer yields: an elastic foundation of K = E / h = 3 G / h (gel_bed.py), its load
    # carried by a few tiles placed on the patch the object presses, instead of a rigid plate on
    # the gel's spring (the ``plate`` level's).
    yields: bool = True
    # The backing's mount and load cell, in series with the layer: stiff enough that the layer
    # carries the compliance (a die face pressed flat: 5.8 N/mm of layer, 50 of mount), and a
    # mass that keeps that spring stable at the physics' 2 ms step. Numerical, not sourced: a
    # real load cell is stiffer still.
    mount_stiffness_n_per_mm: float = 50.0
    mount_mass_kg: float = 0.5

    @property
    def foundation_modulus_n_mm3(self) -> float:
        """The elastic foundation's modulus K = E / h, E = 3 G (incompressible), N/mm^3."""
        return 3.0 * self.shear_modulus_mpa / self.thickness_mm


@dataclass(frozen=True)
class CameraBench:
    """A GelSight-style UVC camera and its LEDs (a GelSight Mini: 320x240 at 25 fps, MJPEG)."""

    # Per-channel noise (levels), measured on the real GelSight Mini's no-contact frame in
    # ../shared/reference: the high-pass residual (frame - Gaussian blur, sigma 1.5 px) of its
    # centre has std R 1.11, G 0.80, B 1.20 (MAD estimate 1.03 / 0.78 / 1.16).
    noise_std: tuple[float, float, float] = (1.1, 0.8, 1.2)
    # Frame-to-frame LED flicker: constant-current LED drivers ripple by about 0.2-0.5 % (and
    # auto-exposure off). 0.3 % of the lit level, one draw per frame for all pixels.
    flicker_fraction: float = 0.003
    # LED warm-up: flux falls as the junction heats, -0.3 to -0.5 %/K for red AlInGaP and
    # -0.1 %/K for green and blue InGaN (LED datasheets' thermal derating), over ~10 K and
    # minutes. Per light (R, G, B), the total fall and its time constant.
    warmup_drop: tuple[float, float, float] = (0.04, 0.01, 0.01)
    warmup_s: float = 300.0
    # How long the sensor may have been on when an episode starts (drawn per reset): a
    # background frame captured at start-up is stale by then, as on a real bench.
    max_on_time_s: float = 1800.0
    # Vignetting of the lights: the gel's rim is lit about half as brightly as its centre (the
    # real no-contact frame: corners 65, centre 135 levels). The contact colour scales with it.
    vignetting: float = 0.5  # relative fall of the lit level from centre to corner
    # Lens: a wide-angle webcam lens behind the gel: mild barrel distortion, k1 (normalised to
    # the half-diagonal) about -0.05 (wide-angle UVC modules, OpenCV calibrations).
    distortion_k1: float = -0.05
    # MJPEG is not modelled: the Mini streams it at its native 3280x2464 and the SDK shrinks
    # that ~7x to 320x240, so its 8x8 blocks fall under one output pixel; the reference frame
    # shows no block edges (boundary/interior gradient ratio 1.00), and the noise above was
    # measured on those compressed frames. Re-encoding at 320x240 gave ratio 1.16-2.2.
    # Latency: a UVC camera delivers a frame one to two frame times after exposure; 25 fps.
    latency_s: float = 0.06
    # Persistent marks on the gel: dust specks and a few scratches (any used GelSight).
    dust_specks: int = 12
    scratches: int = 2


@dataclass(frozen=True)
class StageBench:
    """A modified miniature CNC: the paper's stage has a precision of about 0.04 mm."""

    backlash_mm: float = 0.04  # lead screw with an anti-backlash nut: 0.02-0.08 mm; the paper's 0.04 mm
    repeatability_mm: float = 0.01  # per-move scatter (std) of where the carriage ends


EFFECTS = ("stick", "ball", "die", "gel", "camera", "stage")


@dataclass(frozen=True)
class BenchEffects:
    """Every effect of the bench level. ``enabled`` names the ones that act (all, by default);
    the ablation benchmark switches them one at a time."""

    stick: StickBench = field(default_factory=StickBench)
    ball: BallBench = field(default_factory=BallBench)
    die: DieBench = field(default_factory=DieBench)
    gel: GelBench = field(default_factory=GelBench)
    camera: CameraBench = field(default_factory=CameraBench)
    stage: StageBench = field(default_factory=StageBench)
    enabled: frozenset[str] = frozenset(EFFECTS)

    def part(self, effect: str):
        """The parameters of ``effect`` where it is enabled, else None (that part stays ideal);
        None too for an object with no bench parameters of its own."""
        return getattr(self, effect, None) if effect in self.enabled else None


def effects_for(level: str) -> BenchEffects | None:
    """The effects of a level: all of them for ``bench`` (its gel yields) and ``plate`` (its
    gel a rigid plate), None for ``ideal``."""
    level = check_level(level)
    if level == "ideal":
        return None
    return BenchEffects(gel=GelBench(yields=level == "bench"))
