"""Seeded synthetic subjects: the sim's own face (``sim.face``) and its palette.

A subject is an identity from the sim's generator (proportions, age-like features, a Monk
skin tone, optional facial hair and glasses, a per-subject asymmetry), built into the sim's
own mesh with its own nonlinear articulation. Nothing of the labeller's rig is in it: the
labeller meets a face it does not contain. Same seed (and subject section), same subject,
bit for bit, in any process.
"""

from __future__ import annotations

from dataclasses import dataclass

from capture.errors import ConfigError
from sim.config import SubjectSection
from sim.face.identity import Identity, make_identity, palette
from sim.face.model import SimFace, build_face
from sim.face.regions import Region


@dataclass(frozen=True, eq=False)
class Subject:
    """One synthetic person: identity, face (what the renderer draws), albedo palette."""

    seed: int
    name: str
    identity: Identity
    face: SimFace
    palette: dict[Region, tuple[int, int, int]]
    config: SubjectSection

    @property
    def rig(self) -> SimFace:
        """The face the renderer draws (``sim.render.FaceRigLike``); named as the
        renderer's argument is."""
        return self.face


def _identity(seed: int, cfg: SubjectSection) -> Identity:
    return make_identity(
        seed,
        facial_hair_p=cfg.facial_hair_p,
        glasses_p=cfg.glasses_p,
        asymmetry=cfg.asymmetry,
        age_range=(cfg.age_min, cfg.age_max),
        monk_range=(cfg.monk_min, cfg.monk_max),
    )


def subject_palette(
    seed: int, config: SubjectSection | None = None
) -> dict[Region, tuple[int, int, int]]:
    """The albedo palette of subject ``seed``; cheap, no mesh built."""
    cfg = SubjectSection(seed=seed) if config is None else config
    return palette(_identity(seed, cfg))


def make_subject(seed: int, config: SubjectSection | None = None) -> Subject:
    """The subject of ``seed``: identical for the same seed (and section), in any process.

    Raises:
        ConfigError: ``config.seed`` differs from ``seed``.
    """
    cfg = SubjectSection(seed=seed) if config is None else config
    if cfg.seed != seed:
        raise ConfigError(
            f"make_subject({seed}) got a config for seed {cfg.seed}", hint="Pass matching seeds."
        )
    idn = _identity(seed, cfg)
    return Subject(seed=seed, name=idn.name, identity=idn, face=build_face(idn),
                   palette=palette(idn), config=cfg)  # fmt: skip
