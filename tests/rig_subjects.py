"""Test subjects for the labeller's own unit tests: the labeller's rig, personalised.

The simulator renders its own face (``sim.face``), which the labeller does not contain; a
unit test of the frame fit or of personalization needs the opposite, a subject whose true
rig IS in the labeller's family, so that the recovered weights and warps can be checked
exactly. This module keeps that generator (formerly ``sim.subject``) where it belongs, in
the tests: a smooth identity warp of ``fitting.rig.generic_rig`` (gaussian RBFs) plus
scaled, asymmetric, turned blendshape deltas (10-25% from the generic), and a palette. The
renderer draws it through its painted-rig path. Same seed, same subject.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from capture.errors import ConfigError
from fitting.arkit import BLENDSHAPE_NAMES, INDEX, N_BLENDSHAPES
from fitting.rig import FaceRig, Region, close_lips_delta, generic_rig, warp_field

# Skin tones (BGR), light to dark, roughly along the Monk scale; a subject is sampled between
# two neighbours, so the whole range is covered.
SKIN_TONES_BGR: tuple[tuple[int, int, int], ...] = (
    (222, 231, 246),
    (196, 214, 243),
    (172, 198, 239),
    (132, 176, 222),
    (104, 149, 200),
    (78, 121, 171),
    (58, 95, 139),
    (42, 68, 102),
    (32, 50, 76),
    (26, 36, 52),
)
IRIS_BGR: tuple[tuple[int, int, int], ...] = (
    (30, 50, 85),  # dark brown
    (40, 75, 120),  # brown
    (60, 110, 120),  # hazel
    (85, 120, 80),  # green
    (150, 120, 80),  # blue-grey
    (170, 120, 60),  # blue
)
IRIS_P = (0.45, 0.2, 0.1, 0.07, 0.08, 0.1)  # brown eyes are the most common
HAIR_BGR: tuple[tuple[int, int, int], ...] = (
    (20, 22, 25),  # black
    (30, 40, 60),  # dark brown
    (45, 70, 110),  # brown
    (70, 120, 170),  # blond
    (40, 60, 140),  # red
    (150, 150, 155),  # grey
)
HAIR_P = (0.35, 0.3, 0.2, 0.07, 0.04, 0.04)


@dataclass(frozen=True)
class SubjectConfig:
    """How much subjects vary. Ranges are +- half-widths around the generic rig, in mm or
    relative units; ``seed`` picks one subject.

    Raises:
        ConfigError: a range is negative or out of its realistic bound.
    """

    seed: int
    face_width_mm: float = 6.0  # +- change of the half-width at the cheeks
    face_length_mm: float = 8.0  # +- chin height
    jaw_width_mm: float = 6.0
    nose_size: float = 0.2  # +- relative nose size
    lip_thickness_mm: float = 1.5
    eye_spacing_mm: float = 2.5  # +- per eye
    random_field_mm: float = 1.5
    delta_scale: tuple[float, float] = (0.10, 0.22)  # |1 - scale| range per shape
    delta_asymmetry: float = 0.08
    delta_field: float = 0.08
    delta_turn_rad: float = 0.08

    def __post_init__(self) -> None:
        bounds = {
            "face_width_mm": 15.0,
            "face_length_mm": 20.0,
            "jaw_width_mm": 15.0,
            "nose_size": 0.4,
            "lip_thickness_mm": 4.0,
            "eye_spacing_mm": 6.0,
            "random_field_mm": 5.0,
            "delta_asymmetry": 0.3,
            "delta_field": 0.3,
            "delta_turn_rad": 0.3,
        }
        for name, hi in bounds.items():
            val = getattr(self, name)
            if not 0.0 <= val <= hi:
                raise ConfigError(
                    f"SubjectConfig.{name}={val} outside [0, {hi}]", hint="Use a realistic range."
                )
        lo, hi = self.delta_scale
        if not 0.0 <= lo <= hi <= 0.5:
            raise ConfigError(
                f"SubjectConfig.delta_scale={self.delta_scale} must be 0 <= lo <= hi <= 0.5",
                hint="E.g. (0.10, 0.22).",
            )


@dataclass(frozen=True, eq=False)
class Subject:
    """One synthetic person: true rig, albedo palette (BGR per Region), seed and name."""

    seed: int
    name: str
    rig: FaceRig
    palette: dict[Region, tuple[int, int, int]]
    config: SubjectConfig


def _identity_rbf(
    cfg: SubjectConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres (K,3), sigmas (K,), vectors (K,3) of the identity warp (canonical -> subject)."""
    c, s, v = [], [], []

    def add(centre, sigma, vec):
        c.append(centre)
        s.append(sigma)
        v.append(vec)

    u = lambda: rng.uniform(-1.0, 1.0)  # noqa: E731
    fw = cfg.face_width_mm * u()
    for sx in (-1.0, 1.0):  # cheeks and temples
        add((sx * 62.0, 5.0, -40.0), 30.0, (sx * fw, 0.0, 0.0))
    jw = cfg.jaw_width_mm * u()
    for sx in (-1.0, 1.0):
        add((sx * 50.0, 75.0, -35.0), 24.0, (sx * jw, 0.0, 0.0))
    fl = cfg.face_length_mm * u()
    add((0.0, 95.0, -70.0), 30.0, (0.0, fl, 0.0))
    ns = cfg.nose_size * u()
    add((0.0, 22.0, -125.0), 9.0, (0.0, 0.0, -22.0 * ns))  # tip protrusion
    for sx in (-1.0, 1.0):
        add((sx * 14.0, 26.0, -110.0), 7.0, (sx * 10.0 * ns, 0.0, 0.0))  # alar width
    lt = cfg.lip_thickness_mm * u()
    add((0.0, 44.0, -104.0), 7.0, (0.0, -lt, -0.4 * lt))
    add((0.0, 60.0, -101.0), 7.0, (0.0, lt, -0.4 * lt))
    es = cfg.eye_spacing_mm * u()
    for sx in (-1.0, 1.0):
        add((sx * 31.5, -22.0, -90.0), 16.0, (sx * es, 0.0, 0.0))
    for _ in range(10):  # a little of everything else
        centre = (rng.uniform(-60, 60), rng.uniform(-80, 100), rng.uniform(-110, -20))
        add(centre, rng.uniform(25.0, 45.0), tuple(rng.normal(0.0, cfg.random_field_mm, 3)))
    return np.array(c, dtype=float), np.array(s, dtype=float), np.array(v, dtype=float)


def _smooth_field(points: np.ndarray, rng: np.random.Generator, n: int = 6) -> np.ndarray:
    """A smooth random scalar field of about unit amplitude over the head (RBF sum)."""
    centres = rng.uniform((-70, -100, -110), (70, 110, 20), size=(n, 3))
    sig = rng.uniform(25.0, 45.0, size=n)
    amp = rng.normal(0.0, 1.0, size=(n, 1))
    return warp_field(points, centres, sig, amp)[:, 0]


def _vary_deltas(generic: FaceRig, cfg: SubjectConfig, rng: np.random.Generator) -> np.ndarray:
    v = generic.neutral_mm
    x = v[:, 0]
    out = np.empty_like(generic.deltas_mm)
    lo, hi = cfg.delta_scale
    for i in range(N_BLENDSHAPES):
        d = generic.deltas_mm[i].astype(np.float64)
        scale = 1.0 + rng.choice((-1.0, 1.0)) * rng.uniform(lo, hi)
        asym = 1.0 + cfg.delta_asymmetry * rng.uniform(-1.0, 1.0) * np.tanh(x / 20.0)
        field = 1.0 + cfg.delta_field * np.clip(_smooth_field(v, rng), -2.0, 2.0)
        axis = rng.normal(size=3)
        axis *= cfg.delta_turn_rad / np.linalg.norm(axis)
        factor = scale * asym * field
        if BLENDSHAPE_NAMES[i].startswith("eyeBlink"):
            # A lid travels at least as far as the generic one: paint closes the eye by the
            # generic lid's travel, and a shorter one would bare a strip of painted skin.
            factor = 1.0 + np.abs(factor - 1.0)
        d = d * factor[:, None]
        out[i] = d + np.cross(axis, d)
    out[INDEX["mouthClose"]] = close_lips_delta(out[INDEX["jawOpen"]])
    return out


def subject_palette(seed: int) -> dict[Region, tuple[int, int, int]]:
    """The albedo palette (BGR per Region) of subject ``seed``; cheap, no rig built."""
    return _palette(_rng(seed, 3))


def _rng(seed: int, stream: int) -> np.random.Generator:
    # One stream per aspect, so e.g. a change to the shape variation keeps the skin tones.
    return np.random.default_rng(np.random.PCG64([0x5EED, seed, stream]))


def _palette(rng: np.random.Generator) -> dict[Region, tuple[int, int, int]]:
    t = rng.uniform(0.0, len(SKIN_TONES_BGR) - 1.0)
    k = int(min(np.floor(t), len(SKIN_TONES_BGR) - 2))
    f = t - k
    skin = (1.0 - f) * np.array(SKIN_TONES_BGR[k]) + f * np.array(SKIN_TONES_BGR[k + 1])
    # Lips: darker and redder than the skin (more red, less blue/green, BGR).
    lips = skin * np.array([0.62, 0.58, 0.80]) + np.array([10.0, 5.0, 20.0])
    iris = np.array(IRIS_BGR[rng.choice(len(IRIS_BGR), p=IRIS_P)]) * rng.uniform(0.85, 1.15)
    hair = np.array(HAIR_BGR[rng.choice(len(HAIR_BGR), p=HAIR_P)]) * rng.uniform(0.85, 1.15)
    hair = np.minimum(hair, skin * 0.55)  # brows darker than the skin, so they show
    sclera = np.array([225.0, 232.0, 238.0]) * rng.uniform(0.94, 1.0)
    mouth = np.minimum(skin * 0.25, 60.0) * np.array([0.8, 0.7, 1.2])
    pal = {
        Region.SKIN: skin,
        Region.LIPS: lips,
        Region.SCLERA: sclera,
        Region.IRIS: iris,
        Region.PUPIL: np.array([12.0, 12.0, 14.0]),
        Region.BROW: hair,
        Region.MOUTH_INTERIOR: mouth,
        Region.TEETH: np.array([215.0, 228.0, 235.0]) * rng.uniform(0.9, 1.0),
        Region.TONGUE: np.array([105.0, 105.0, 185.0]) * rng.uniform(0.85, 1.0),
        Region.NOSTRIL: skin * 0.35,
        Region.EYELID_LINE: np.minimum(hair, skin * 0.35) * 0.8,
    }
    return {r: tuple(int(np.clip(round(c), 0, 255)) for c in col) for r, col in pal.items()}


def make_rig_subject(seed: int, config: SubjectConfig | None = None) -> Subject:
    """The subject of ``seed``: identical for the same seed (and config), in any process.

    Raises:
        ConfigError: ``config.seed`` differs from ``seed``.
    """
    cfg = SubjectConfig(seed=seed) if config is None else config
    if cfg.seed != seed:
        raise ConfigError(
            f"make_rig_subject({seed}) got a config for seed {cfg.seed}",
            hint="Pass matching seeds.",
        )
    gen = generic_rig()
    centres, sigmas, vectors = _identity_rbf(cfg, _rng(seed, 1))
    neutral = gen.neutral_mm + warp_field(gen.neutral_mm, centres, sigmas, vectors)
    deltas = _vary_deltas(gen, cfg, _rng(seed, 2))
    palette = subject_palette(seed)
    name = f"sim-{seed:04d}"
    prov = {
        "generator": "tests.rig_subjects.make_rig_subject",
        "seed": seed,
        "base": json.loads(gen.provenance),
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
    }
    rig = FaceRig(
        neutral_mm=neutral,
        faces=gen.faces,
        deltas_mm=deltas.astype(np.float32),
        landmark_vertices=gen.landmark_vertices,
        name=name,
        provenance=json.dumps(prov),
        seam_mm=gen.seam_mm,
        nostril_mm=gen.nostril_mm,
        warp_centres_mm=centres,
        warp_sigmas_mm=sigmas,
        warp_vectors_mm=vectors,
    )
    return Subject(seed=seed, name=name, rig=rig, palette=palette, config=cfg)
