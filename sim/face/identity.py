"""Seeded identities of the sim's own generator, and their palettes.

An :class:`Identity` is every number that makes one synthetic person: proportions (face
width and length, jaw, nose, lips, mouth, eye spacing, brows, chin, cheeks), an age-like
factor (sagging jowls, deeper folds, under-eye shadows, thinner lips, greying hair), a skin
tone anywhere on the Monk scale (1-10, continuous, with a warm/cool undertone), iris and
hair colours, optional facial hair (stubble or a beard) and glasses, and a per-subject
asymmetry (eye and brow heights, mouth corner height, nose deviation, and left/right gains
of the articulation). Everything is drawn from numpy's PCG64 seeded with the subject's seed,
one stream per aspect, so the same seed gives the same person in any process and a change
to one aspect keeps the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.face.regions import Region

# The Monk Skin Tone scale (Google, 2022, CC-BY-4.0), its ten swatches as sRGB hex:
# light (1) to dark (10). A subject's tone is interpolated between neighbours.
MONK_HEX: tuple[str, ...] = (
    "f6ede4", "f3e7db", "f7ead0", "eadaba", "d7bd96",
    "a07e56", "825c43", "604134", "3a312a", "292420",
)  # fmt: skip

IRIS_BGR: tuple[tuple[int, int, int], ...] = (
    (30, 50, 85),  # dark brown
    (40, 75, 120),  # brown
    (60, 110, 120),  # hazel
    (85, 120, 80),  # green
    (150, 120, 80),  # blue-grey
    (170, 120, 60),  # blue
)
IRIS_P = (0.45, 0.2, 0.1, 0.07, 0.08, 0.1)
HAIR_BGR: tuple[tuple[int, int, int], ...] = (
    (20, 22, 25),  # black
    (30, 40, 60),  # dark brown
    (45, 70, 110),  # brown
    (70, 120, 170),  # blond
    (40, 60, 140),  # red
)
HAIR_P = (0.35, 0.3, 0.22, 0.08, 0.05)
FRAME_BGR: tuple[tuple[int, int, int], ...] = ((25, 25, 28), (40, 60, 95), (150, 150, 155))

FACIAL_HAIR = ("none", "stubble", "beard")


def monk_bgr(tone: float) -> np.ndarray:
    """The sRGB BGR colour of Monk tone ``tone`` (1..10, continuous)."""
    t = float(np.clip(tone, 1.0, 10.0)) - 1.0
    k = min(int(np.floor(t)), 8)
    f = t - k
    rgb = [np.array([int(h[i : i + 2], 16) for i in (0, 2, 4)], float) for h in MONK_HEX]
    c = (1.0 - f) * rgb[k] + f * rgb[k + 1]
    return c[::-1].copy()


@dataclass(frozen=True)
class Asymmetry:
    """Left/right differences of one subject; mm, or relative gains (1 = symmetric)."""

    eye_dy_mm: float  # the left eye this much lower than the right
    brow_dy_mm: float
    mouth_dy_mm: float  # the left mouth corner lower
    nose_dx_mm: float  # the nose tip off the midline
    smile_gain_left: float
    smile_gain_right: float
    blink_gain_left: float
    blink_gain_right: float
    brow_gain_left: float
    brow_gain_right: float


@dataclass(frozen=True)
class Identity:
    """One synthetic person (see the module docstring); relative scales are 1 on average."""

    seed: int
    width: float
    length: float
    jaw_width: float
    nose_length: float
    nose_width: float
    nose_projection: float
    lip_upper_mm: float
    lip_lower_mm: float
    mouth_half_width_mm: float
    eye_half_spacing_mm: float
    eye_opening: float
    brow_height_mm: float
    brow_thickness_mm: float
    chin_projection_mm: float
    cheek_fullness: float
    age: float  # 0 (about 20) .. 1 (about 75)
    monk_tone: float  # 1..10
    undertone: float  # -1 cool .. +1 warm
    iris_bgr: tuple[float, float, float]
    hair_bgr: tuple[float, float, float]
    facial_hair: str
    glasses: bool
    frame_bgr: tuple[float, float, float]
    asymmetry: Asymmetry

    @property
    def name(self) -> str:
        return f"sim-{self.seed:04d}"


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.PCG64([0x51FACE, seed, stream]))


def make_identity(
    seed: int,
    *,
    facial_hair_p: float = 0.3,
    glasses_p: float = 0.15,
    asymmetry: float = 1.0,
    age_range: tuple[float, float] = (0.0, 1.0),
    monk_range: tuple[float, float] = (1.0, 10.0),
) -> Identity:
    """The identity of ``seed`` (deterministic). The keyword arguments are the subject
    section's knobs (``sim.config.SubjectSection``), already checked there."""
    shape = _rng(seed, 1)
    u = lambda lo, hi: float(shape.uniform(lo, hi))  # noqa: E731
    width, length, jaw = u(0.93, 1.07), u(0.93, 1.08), u(0.88, 1.10)
    nose_l, nose_w, nose_p = u(0.88, 1.14), u(0.85, 1.25), u(0.82, 1.18)
    lip_u, lip_l = u(6.0, 9.0), u(7.5, 11.0)
    mouth_hw, eye_hs = u(22.0, 26.5), u(29.5, 33.0)
    eye_open, brow_h, brow_t = u(0.9, 1.15), u(-3.0, 3.0), u(4.5, 7.5)
    chin, cheek = u(-4.0, 4.0), u(0.0, 1.0)
    looks = _rng(seed, 2)
    age = float(looks.uniform(*age_range))
    tone = float(looks.uniform(*monk_range))
    undertone = float(looks.uniform(-1.0, 1.0))
    iris = np.array(IRIS_BGR[looks.choice(len(IRIS_BGR), p=IRIS_P)]) * looks.uniform(0.85, 1.15)
    hair = np.array(HAIR_BGR[looks.choice(len(HAIR_BGR), p=HAIR_P)]) * looks.uniform(0.85, 1.15)
    grey = float(np.clip((age - 0.55) / 0.45, 0.0, 1.0)) * looks.uniform(0.3, 1.0)
    hair = (1.0 - grey) * hair + grey * np.array([150.0, 150.0, 155.0])
    extras = _rng(seed, 3)
    hair_draw, glasses_draw = extras.random(), extras.random()
    facial = "none"
    if hair_draw < facial_hair_p:
        facial = "stubble" if hair_draw < 0.55 * facial_hair_p else "beard"
    frame = FRAME_BGR[extras.choice(len(FRAME_BGR))]
    a = _rng(seed, 4)
    s = asymmetry

    def gain() -> float:
        return float(1.0 + s * a.uniform(-0.12, 0.12))

    asym = Asymmetry(
        eye_dy_mm=s * a.uniform(-1.2, 1.2),
        brow_dy_mm=s * a.uniform(-1.8, 1.8),
        mouth_dy_mm=s * a.uniform(-1.2, 1.2),
        nose_dx_mm=s * a.uniform(-1.2, 1.2),
        smile_gain_left=gain(),
        smile_gain_right=gain(),
        blink_gain_left=1.0,  # a lid that closes less would leave the eye open in a blink
        blink_gain_right=1.0,
        brow_gain_left=gain(),
        brow_gain_right=gain(),
    )
    return Identity(
        seed=seed, width=width, length=length, jaw_width=jaw, nose_length=nose_l,
        nose_width=nose_w, nose_projection=nose_p, lip_upper_mm=lip_u * (1.0 - 0.2 * age),
        lip_lower_mm=lip_l * (1.0 - 0.15 * age), mouth_half_width_mm=mouth_hw,
        eye_half_spacing_mm=eye_hs, eye_opening=eye_open, brow_height_mm=brow_h,
        brow_thickness_mm=brow_t, chin_projection_mm=chin, cheek_fullness=cheek, age=age,
        monk_tone=tone, undertone=undertone, iris_bgr=tuple(float(c) for c in iris),
        hair_bgr=tuple(float(c) for c in hair), facial_hair=facial,
        glasses=bool(glasses_draw < glasses_p), frame_bgr=tuple(float(c) for c in frame),
        asymmetry=asym,
    )  # fmt: skip


def palette(idn: Identity) -> dict[Region, tuple[int, int, int]]:
    """Albedo per material (sRGB BGR 0-255): the base colours the mesh's vertex colours vary."""
    skin = monk_bgr(idn.monk_tone)
    # undertone: warm adds red/yellow, cool adds a little blue
    skin = skin * (1.0 + 0.04 * idn.undertone * np.array([-1.0, 0.2, 1.0]))
    lips = skin * np.array([0.62, 0.58, 0.80]) + np.array([10.0, 5.0, 20.0])
    hair = np.minimum(np.array(idn.hair_bgr), skin * 0.55)  # darker than the skin, so it shows
    sclera = np.array([222.0, 230.0, 238.0])
    mouth = np.minimum(skin * 0.25, 60.0) * np.array([0.8, 0.7, 1.2])
    pal = {
        Region.SKIN: skin,
        Region.LIPS: lips,
        Region.SCLERA: sclera,
        Region.IRIS: np.array(idn.iris_bgr),
        Region.PUPIL: np.array([12.0, 12.0, 14.0]),
        Region.BROW: hair,
        Region.MOUTH_INTERIOR: mouth,
        Region.TEETH: np.array([200.0, 220.0, 232.0]),
        Region.TONGUE: np.array([105.0, 105.0, 185.0]),
        Region.NOSTRIL: skin * 0.35,
        Region.EYELID_LINE: np.minimum(hair, skin * 0.35) * 0.8,
        Region.GUM: np.array([120.0, 120.0, 200.0]),
        Region.FRAME: np.array(idn.frame_bgr),
        Region.BEARD: hair,
    }
    return {r: tuple(int(np.clip(round(c), 0, 255)) for c in col) for r, col in pal.items()}
