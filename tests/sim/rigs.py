"""A quick personalised rig for sim tests and benches (cheaper than ``avrig enroll``)."""

from __future__ import annotations

from typing import Any

import numpy as np


def quick_rig(subject_seed: int) -> Any:
    """The sim subject's rig, personalised from 14 depth renders: 8 neutral yaws and 3 frames
    each of the enrollment script's two jaw holds, wide and small (which calibrate the jaw,
    personalize steps 4 and 5), with no expression refinement (``expression_rounds=0``
    measures and keeps the transfer): CI time.
    """
    from fitting.personalize import EnrollFrame, PersonalizeConfig, locked_for, personalize
    from fitting.rig import generic_rig
    from sim.render import RenderConfig, Renderer, oak_d_calibration
    from sim.subject import make_subject

    s = make_subject(subject_seed)
    cal = oak_d_calibration()
    ren = Renderer(cal, s.rig, s.palette, RenderConfig(cast_threads=1))
    frames = []
    for k, yaw in enumerate(np.linspace(-0.3, 0.3, 8)):
        pose = np.array([0.05 * np.sin(k), yaw, 0.0, 0.0, 0.0, 600.0])
        r = ren.render(np.zeros(52), pose, 0.0, np.random.default_rng(100 + k))
        frames.append(EnrollFrame("neutral", r.depth_mm, None, np.zeros(52), np.ones(52, bool)))
    holds = (
        ("jaw_open", {"jawOpen": 0.9, "mouthLowerDownLeft": 0.3, "mouthLowerDownRight": 0.3}),
        ("jaw_small", {"jawOpen": 0.3, "mouthLowerDownLeft": 0.1, "mouthLowerDownRight": 0.1}),
    )
    for h, (name, jaw) in enumerate(holds):
        w_jaw, locked = locked_for(jaw)
        for k, yaw in enumerate((-0.2, 0.0, 0.2)):
            pose = np.array([0.0, yaw, 0.0, 0.0, 0.0, 600.0])
            r = ren.render(w_jaw, pose, 0.0, np.random.default_rng(200 + 10 * h + k))
            frames.append(EnrollFrame(name, r.depth_mm, None, w_jaw, locked))
    pcfg = PersonalizeConfig(identity_rounds=3, expression_rounds=0)
    rig, _ = personalize(generic_rig(), frames, cal, pcfg)
    return rig
