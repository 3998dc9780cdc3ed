"""Personalization on rendered neutral frames of a synthetic subject: the identity warp
brings the rig's neutral towards the subject's; too few frames is a clear error."""

from __future__ import annotations

import numpy as np
import pytest

from fitting.personalize import EnrollFrame, PersonalizeConfig, PersonalizeError, personalize
from fitting.rig import generic_rig


def _neutral_frames(n: int):
    from sim.render import RenderConfig, Renderer, oak_d_calibration
    from sim.subject import make_subject

    s = make_subject(4)
    cal = oak_d_calibration()
    ren = Renderer(cal, s.rig, s.palette, RenderConfig(cast_threads=1))
    frames = []
    for k, yaw in enumerate(np.linspace(-0.3, 0.3, n)):
        pose = np.array([0.05 * np.sin(k), yaw, 0.0, 0.0, 0.0, 600.0])
        r = ren.render(np.zeros(52), pose, 0.0, np.random.default_rng(k), with_depth=True)
        frames.append(EnrollFrame("neutral", r.depth_mm, None, np.zeros(52),
                                  np.ones(52, dtype=bool)))  # fmt: skip
    return s, cal, frames


def test_identity_fit_moves_the_neutral_towards_the_subject() -> None:
    s, cal, frames = _neutral_frames(8)
    gen = generic_rig()
    rig, report = personalize(gen, frames, cal, PersonalizeConfig(identity_rounds=3))
    face = np.nonzero(gen.neutral_mm[:, 2] < -60.0)[0]  # the front of the face, seen by depth

    def shape_error(v: np.ndarray) -> float:
        # after the best rigid alignment: a head frame is only defined up to one
        a, b = v[face], s.rig.neutral_mm[face]
        ca, cb = a.mean(0), b.mean(0)
        u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
        r = (u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt).T
        return float(np.linalg.norm((a - ca) @ r.T + cb - b, axis=1).mean())

    err_generic = shape_error(gen.neutral_mm)
    err_personal = shape_error(rig.neutral_mm)
    assert err_personal < 0.8 * err_generic, (err_generic, err_personal)
    assert report.neutral_rms_mm < report.neutral_rms_generic_mm
    prov = rig.provenance_dict
    assert prov["residuals"]["neutral_frames"] == 8 and "config" in prov
    # the warp is the rig's own: paint still finds the eyes on the personalised neutral
    assert rig.warp_centres_mm.shape[0] > 0


def test_too_few_neutral_frames_is_an_error_with_a_hint() -> None:
    _s, cal, frames = _neutral_frames(2)
    with pytest.raises(PersonalizeError) as e:
        personalize(generic_rig(), frames, cal)
    assert e.value.hint
