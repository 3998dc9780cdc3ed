"""Personalization (paper §3): the subject's own rig from an enrollment take.

Three steps, each a linear least-squares problem on ray correspondences (see
:mod:`fitting.frame_fit`), alternating with per-frame rigid fits:

1. **Identity.** The subject's neutral is the generic one moved by a smooth warp,
   ``n' = n + sum_k phi_k(n) c_k``: gaussian RBFs (``identity_spacing_mm`` apart,
   ``identity_sigma_mm`` wide) over the face, with 3-D coefficients ``c_k``. Neutral frames seen
   at several head poses (the enrollment turns the head) give point-to-plane rows linear in
   ``c``; a ridge keeps the warp small where the depth sees little. Each frame's pose is
   refitted with the new neutral, three rounds. The warp is the rig's own ``warp_*`` field, so
   paint (eyes, lips) follows it.
1b. **Detail** (:func:`_fit_detail`, ``detail_rounds``): the warp is 22 mm coarse; each
   vertex of the neutral then moves along its normal (a membrane and a ridge keep unseen
   vertices where the warp put them), for the lips', lids' and chin's own shapes.
2. **Deformation transfer.** Each generic delta is carried into the local frame of the new
   neutral: ``d' = J(n) d`` with ``J = I + dW/dn`` the warp's Jacobian (a wider cheek stretches
   a smile with it). mouthClose is rebuilt from the subject's jawOpen (the rig's rule: lips meet
   at jawOpen = mouthClose).
3. **Expression refinement** (after example-based facial rigging, Li et al. 2010). No
   person performs a hold exactly (a late start, an under- or overshoot, a blink, a jaw
   that drops a little during a smile), so with ``hold_model="float"`` a hold is not taken as
   its prompt: every frame is fitted with the shapes the prompt does not name
   floating (pulled towards 0) and the prompted ones free (pulled weakly to the prompt),
   which reads each frame's achieved intensity relative to the hold's plateau (its median:
   the plateau is the prompt; see :func:`achieved_intensity`); the frame is then refitted
   with the prompted shapes at the prompt times that intensity and the rest floating, and
   those are the weights the deltas are refined under. Each shape's transferred delta
   ``T_s`` is corrected by a smooth gain field and a small turn, ``D_s = T_s (1 + a_s + b_s
   tanh(x/20) + sum_j e_sj psi_j) + omega_s x T_s``: a per-shape scale, left/right
   asymmetry, a coarse RBF field and a rotation, 13 numbers a shape, regularised towards
   the transferred delta (``expression_ridge``). Every other hold frame is held out; the
   refinement is kept only if it lowers their residual by ``expression_min_gain`` (2%),
   else the transferred deltas stay. A hold given more frames than
   ``max_frames_per_hold`` keeps its stillest (:func:`select_stable_frames`).
4. **Jaw calibration** (:func:`calibrate_jaw`): the jawOpen delta is scaled so that the
   labeller's own fit of the jaw holds returns their plateau's prompted jawOpen
   (mouthClose rebuilt). The scale is the subject's, measured on their own holds.
5. **Jaw map** (:func:`fit_rig_jaw_map`, ``jaw_map``): one scale cannot make a linear jaw
   match a hinged one at every opening, so the labeller's reading of the neutral (0) and of
   each jaw hold (the wide 0.9 and the small 0.3: the holds whose largest prompted weight is
   jawOpen) gives the knots of a monotone piecewise-linear map from the rig's jawOpen to the
   prompted one (:mod:`fitting.jaw_map`), stored in the rig (``FaceRig.jaw_map``) and
   applied to every label. Bad readings (holds out of order) leave the map out, with why.
6. **Label map** (:func:`fit_rig_label_map`, ``label_map``): the labeller's own reading of
   every hold frame (:func:`hold_readings`) against its prompt gives each control a linear
   map from the readings (:mod:`fitting.label_map`), stored in the rig
   (``FaceRig.label_map``) and applied to every label after the jaw map: the shapes a
   linear rig reads where the face made none (a chin taken back with jawForward and
   mouthShrugLower whenever the jaw opens) come out. jawOpen, mouthClose, gaze and blinks
   are not mapped.

Raises :class:`PersonalizeError` (with what to do) when the take has too few usable frames.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from capture.errors import AvrigError
from capture.messages import CameraCalibration
from fitting.arkit import BLINK_SHAPES, INDEX, N_BLENDSHAPES
from fitting.frame_fit import GAZE_SHAPES, FitConfig, FitResult, FrameFitter
from fitting.geometry import axis_angle_to_matrix
from fitting.ray_cast import Hits
from fitting.rig import FaceRig, close_lips_delta
from fitting.solve import SolveConfig

F64 = npt.NDArray[np.float64]


class PersonalizeError(AvrigError):
    """The enrollment take cannot make a rig (no face, no neutral, too few frames)."""


@dataclass(frozen=True)
class EnrollFrame:
    """One depth frame of an enrollment take with what was prompted then.

    ``weights`` are the prompted expression's weights (52) and ``locked`` says which of them
    the prompt speaks for (the prompted shapes, and zeros for every other shape except
    blinks and gaze, which the subject does on their own). How far a performance is taken
    to follow them is :class:`PersonalizeConfig`'s ``hold_model``.
    """

    segment: str
    depth_mm: npt.NDArray[np.uint16]
    bgr: npt.NDArray[np.uint8] | None
    weights: F64
    locked: npt.NDArray[np.bool_]
    t_host_ns: int = 0


HOLD_MODELS = ("float", "locked")


@dataclass(frozen=True)
class PersonalizeConfig:
    """How a rig is built (see the module docstring).

    Holds: ``hold_model = "float"`` does not take a hold as performed exactly: the shapes the prompt does not name float (pulled towards 0 with
    ``float_prior``, the fit's prior units: per-1000-pairs mm^2 per unit weight^2), the
    prompted shapes are fitted too (pulled weakly to the prompt, ``prompt_prior``) to read
    each frame's achieved intensity relative to the hold's plateau (its median, which is
    the prompt), within ``intensity_range``; the refinement then uses the prompt scaled by
    that intensity and the floating shapes as fitted. ``"locked"`` (the default): every shape
    the prompt names or leaves at 0 is held at the prompt (the model before). Why still
    locked: on the current sim, whose enrollment holds are performed exactly, the floating
    holds' rig labelled the 8 s bench takes worse (jawOpen MAE 0.029 against 0.008, lips
    closed at /p b m/ 79% against 97%, docs/labeller.md); they are for the new sim's
    performed holds, where that is to be measured before they become the default. ``max_frames_per_hold``
    (> 0): a hold given more frames keeps the stillest ones (:func:`select_stable_frames`).
    """

    identity_spacing_mm: float = 22.0
    identity_sigma_mm: float = 24.0
    identity_ridge: float = 3.0
    identity_rounds: int = 3
    detail_rounds: int = 2
    detail_smooth: float = 1.0
    detail_ridge: float = 0.01
    detail_max_mm: float = 6.0
    identity_rigid_weight: float = 0.0  # >0 holds the warp's rigid part at 0 (off: measured worse)
    identity_icp_mm: tuple[float, ...] = (15.0, 6.0)  # round 1's ICP stages from the last pose
    expression_ridge: float = 0.05
    expression_rounds: int = 1
    expression_field_sigma_mm: float = 35.0
    expression_field: bool = True
    expression_asymmetry: bool = True
    expression_turn: bool = True
    expression_max_gain: float = 0.4
    expression_max_turn_rad: float = 0.15
    expression_max_mm: float = 15.0
    expression_min_gain: float = 0.02  # held-out RMS must fall by this share, else no refinement
    jaw_calibration_rounds: int = 2
    jaw_max_gain: float = 0.3  # step 4 scales the jawOpen delta by at most 1 +- this
    jaw_map: bool = True  # step 5: the labels' jawOpen through the holds' monotone map
    label_map: bool = True  # step 6: every label through the holds' linear map
    label_map_ridge: float = 1.0  # step 6's pull towards the identity (chosen on subject 4)
    hold_model: str = "locked"
    prompt_prior: float = 0.002
    float_prior: float = 0.5
    intensity_range: tuple[float, float] = (0.3, 1.6)
    max_frames_per_hold: int = 0
    fit: FitConfig = field(
        default_factory=lambda: FitConfig(
            iterations=3, gaze=False, solve=SolveConfig(w_l1=1.0, w_prior=0.0, w_landmark=0.0)
        )
    )

    def __post_init__(self) -> None:
        if min(self.identity_spacing_mm, self.identity_sigma_mm) <= 0:
            raise ValueError("identity spacing and sigma must be > 0")
        if min(self.identity_ridge, self.expression_ridge) < 0:
            raise ValueError("ridges must be >= 0")
        if self.hold_model not in HOLD_MODELS:
            raise ValueError(f"hold_model must be one of {HOLD_MODELS}")
        if min(self.prompt_prior, self.float_prior) < 0:
            raise ValueError("prompt_prior and float_prior must be >= 0")
        if not 0 < self.intensity_range[0] <= 1 <= self.intensity_range[1]:
            raise ValueError("intensity_range must be (lo, hi) with 0 < lo <= 1 <= hi")
        if self.max_frames_per_hold < 0:
            raise ValueError("max_frames_per_hold must be >= 0 (0: use every frame given)")


@dataclass(frozen=True)
class PersonalizeReport:
    """Fit residuals (point-to-plane RMS, mm) before and after each step."""

    neutral_frames: int
    expression_frames: int
    neutral_rms_generic_mm: float
    neutral_rms_mm: float
    expression_rms_transferred_mm: float
    expression_rms_mm: float
    seconds: float
    jaw_gain: float = float("nan")  # step 4's scale of the jawOpen delta (nan: not run)
    jaw_map_knots: int = 0  # step 5's knots (0: no map, the labels' jawOpen as fitted)
    # step 6: the hold frames' mean |reading - prompt| over the shapes the map corrects,
    # before and after it (the frames it was fitted on; nan: not run)
    label_map_before: float = float("nan")
    label_map_after: float = float("nan")

    def as_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _grid_centres(points: F64, spacing: float) -> F64:
    """One centre per occupied voxel of ``spacing`` mm: the mean of its points."""
    keys = np.floor(points / spacing).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    sums = np.zeros((inv.max() + 1, 3))
    np.add.at(sums, inv, points)
    counts = np.bincount(inv).astype(np.float64)
    return sums[counts >= 5] / counts[counts >= 5, None]


def _gauss(points: F64, centres: F64, sigma: float) -> F64:
    d2 = ((points[:, None, :] - centres[None]) ** 2).sum(-1)
    return np.exp(-0.5 * d2 / sigma**2)


def _pairs(
    fitter: FrameFitter, frame: EnrollFrame, w: F64, pose: F64, max_mm: float = 6.0
) -> tuple[Hits, F64, F64] | None:
    """Ray pairs of a frame at the fitted ``(w, pose)`` within ``max_mm``: the hits, each
    pair's unit normal turned into the head frame (R' m), and their residuals."""
    hits = fitter.cast(w, pose, frame.depth_mm)
    if hits.n < 200:
        return None
    rot = axis_angle_to_matrix(pose[:3])
    m = hits.normal / np.linalg.norm(hits.normal, axis=1, keepdims=True)
    r0 = (hits.z_rig - hits.z_obs) * np.einsum("ij,ij->i", m, hits.dirs)
    keep = np.abs(r0) < max_mm
    return hits.select(keep), m[keep] @ rot, r0[keep]


def _rig_with(
    base: FaceRig,
    neutral: F64,
    deltas: F64,
    centres: F64,
    sigmas: F64,
    vectors: F64,
    name: str,
    provenance: dict,
    jaw_map: F64 | None = None,
    label_map: F64 | None = None,
) -> FaceRig:
    return FaceRig(
        neutral_mm=neutral,
        faces=base.faces,
        deltas_mm=deltas.astype(np.float32),
        landmark_vertices=base.landmark_vertices,
        name=name,
        provenance=json.dumps(provenance),
        seam_mm=base.seam_mm,
        nostril_mm=base.nostril_mm,
        warp_centres_mm=centres,
        warp_sigmas_mm=sigmas,
        warp_vectors_mm=vectors,
        jaw_map=np.zeros((0, 2)) if jaw_map is None else jaw_map,
        label_map=np.zeros((0, N_BLENDSHAPES + 1)) if label_map is None else label_map,
    )


def prompted_mask(frame: EnrollFrame) -> npt.NDArray[np.bool_]:
    """The shapes the prompt of ``frame`` names (known and non-zero)."""
    return frame.locked & (frame.weights > 0)


def _fit_hold(
    fitter: FrameFitter,
    frame: EnrollFrame,
    w0: F64,
    pose0: F64,
    cfg: PersonalizeConfig,
    intensity: float | None = None,
) -> FitResult:
    """One hold frame's fit under ``cfg.hold_model``.

    ``locked``: every known shape held at ``w0`` (the prompt). ``float``: without
    ``intensity``, every shape fitted, the known ones pulled to the prompt (prompted:
    ``prompt_prior``, not prompted: ``float_prior`` towards 0); with it, the prompted shapes
    held at the prompt times ``intensity`` and the others floating as before.
    """
    if cfg.hold_model == "locked":
        return fitter.fit(w0, pose0, depth_mm=frame.depth_mm, locked=frame.locked)
    prompted = prompted_mask(frame)
    k = np.where(frame.locked, cfg.float_prior, 0.0)
    k[prompted] = cfg.prompt_prior
    if intensity is None:
        return fitter.fit(w0, pose0, depth_mm=frame.depth_mm, prior=frame.weights, prior_weight=k)
    w = np.asarray(w0, dtype=np.float64).copy()
    w[prompted] = frame.weights[prompted] * intensity
    return fitter.fit(w, pose0, depth_mm=frame.depth_mm, prior=w, prior_weight=k, locked=prompted)


def achieved_intensity(
    frames: Sequence[EnrollFrame], fitted: Sequence[F64], cfg: PersonalizeConfig
) -> F64:
    """Each hold frame's achieved intensity of its prompt, relative to its hold's plateau.

    A frame's reading is the least-squares scale of the prompted shapes' fitted weights on
    the prompt; a hold's plateau is the median reading of its frames (a late start, a
    tremor or an overshoot moves a few frames, not the median), and the plateau is taken to
    be the prompt: a whole hold performed uniformly under or over its prompt is a rig whose
    delta is that much smaller or larger, and nothing in one hold tells the two apart.
    Frames without prompted shapes read 1.
    """
    reading = np.ones(len(frames))
    for i, (fr, w) in enumerate(zip(frames, fitted, strict=True)):
        s = prompted_mask(fr)
        den = float(fr.weights[s] @ fr.weights[s])
        reading[i] = float(np.asarray(w)[s] @ fr.weights[s]) / den if den > 0 else np.nan
    out = np.ones(len(frames))
    lo, hi = cfg.intensity_range
    for seg in {f.segment for f in frames}:
        idx = [i for i, f in enumerate(frames) if f.segment == seg and np.isfinite(reading[i])]
        if not idx:
            continue
        plateau = float(np.median(reading[idx]))
        if plateau > 1e-3:
            out[idx] = np.clip(reading[idx] / plateau, lo, hi)
    return out


def select_stable_frames(
    weights: F64, k: int, min_gap: int = 2, min_level: float = 0.7
) -> list[int]:
    """The ``k`` frames of a hold (fitted weights, T x 52, in time order) where the face is
    most still: the smallest central difference of the weights, at least ``min_gap`` frames
    apart, among the frames where the expression is held (its size, the weights' norm, at
    least ``min_level`` of the window's 90th percentile: before a late start the face is
    still too, at rest). The enrollment's hold frames are chosen by it, not by the prompt's
    clock alone (a subject starts late, overshoots and settles, trembles)."""
    w = np.asarray(weights, dtype=np.float64)
    t = len(w)
    if t <= k:
        return list(range(t))
    speed = np.zeros(t)
    speed[1:-1] = np.linalg.norm(w[2:] - w[:-2], axis=1) / 2.0
    speed[0] = np.linalg.norm(w[1] - w[0])
    speed[-1] = np.linalg.norm(w[-1] - w[-2])
    size = np.linalg.norm(w, axis=1)
    top = float(np.percentile(size, 90))
    if top > 0.05:  # an expression (a neutral hold has no size to reach)
        held = size >= min_level * top
        if held.sum() >= k:
            speed = np.where(held, speed, np.inf)
    chosen: list[int] = []
    for i in np.argsort(speed, kind="stable"):
        if all(abs(int(i) - j) >= min_gap for j in chosen):
            chosen.append(int(i))
        if len(chosen) == k:
            break
    return sorted(chosen)


def _stillest(
    generic: FaceRig,
    frames: Sequence[EnrollFrame],
    calibration: CameraCalibration,
    k: int,
    pose0: F64,
) -> list[EnrollFrame]:
    """Per hold (consecutive frames of one segment), the ``k`` stillest frames by the
    labeller's free fit with ``generic`` (:func:`select_stable_frames`)."""
    fitter = FrameFitter(generic, calibration, FitConfig(gaze=False))
    out: list[EnrollFrame] = []
    i = 0
    while i < len(frames):
        j = i
        while j < len(frames) and frames[j].segment == frames[i].segment:
            j += 1
        hold = list(frames[i:j])
        if len(hold) > k:
            pose = fitter.coarse_pose(hold[0].depth_mm, pose0, hold[0].weights)
            w = hold[0].weights.copy()
            ws = []
            for fr in hold:
                res = fitter.fit(w, pose, depth_mm=fr.depth_mm)
                w, pose = res.weights, res.pose
                ws.append(w)
            hold = [hold[m] for m in select_stable_frames(np.asarray(ws), k)]
        out.extend(hold)
        i = j
    return out


def personalize(
    generic: FaceRig,
    frames: Sequence[EnrollFrame],
    calibration: CameraCalibration,
    cfg: PersonalizeConfig | None = None,
    *,
    name: str = "subject",
    provenance: dict | None = None,
    pose0: F64 | None = None,
    progress: Callable[[str], None] | None = None,
    map_frames: Sequence[EnrollFrame] | None = None,
) -> tuple[FaceRig, PersonalizeReport]:
    """Build a subject's rig from enrollment frames (see the module docstring).

    Args:
        generic: the rig to start from (``generic_rig()``).
        frames: depth frames of the enrollment's holds; those of the ``neutral`` segment
            shape the identity, the others refine the expressions.
        pose0: a rough head pose for the first frame (default: 600 mm in front, facing the
            camera); the first frame starts with a coarse rigid ICP.
        provenance: recorded in the rig with the fit residuals.
        map_frames: the hold frames step 6 reads (default ``frames``): the label map has
            53 numbers a shape to learn and gains from more frames than the rig is built
            from (``avrig enroll --map-frames-per-hold``).

    Raises:
        PersonalizeError: fewer than 3 neutral frames, or no face in the depth.
    """
    cfg = cfg or PersonalizeConfig()
    say = progress or (lambda _m: None)
    t_start = time.perf_counter()
    p0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 600.0]) if pose0 is None else np.asarray(pose0)
    if cfg.max_frames_per_hold > 0:
        frames = _stillest(generic, frames, calibration, cfg.max_frames_per_hold, p0)
    neutral_frames = [f for f in frames if f.segment == "neutral"]
    expr_frames = [f for f in frames if f.segment != "neutral"]
    if len(neutral_frames) < 3:
        raise PersonalizeError(
            f"the enrollment has {len(neutral_frames)} neutral depth frames (need >= 3)",
            hint="Record the whole enrollment (avrig enroll) and keep the face in view.",
        )
    n_g = np.asarray(generic.neutral_mm, dtype=np.float64)
    d_g = np.asarray(generic.deltas_mm, dtype=np.float64)

    # ---- 1. identity ---------------------------------------------------------------------
    fitter = FrameFitter(generic, calibration, cfg.fit)
    face_v = np.unique(fitter.faces[fitter.tris])
    front = face_v[n_g[face_v, 2] < -30.0]
    centres = _grid_centres(n_g[front], cfg.identity_spacing_mm)
    sig = cfg.identity_sigma_mm
    phi = _gauss(n_g, centres, sig)  # (V, K)
    k = centres.shape[0]
    start = fitter.coarse_pose(neutral_frames[0].depth_mm, p0, np.zeros(N_BLENDSHAPES))
    poses = [start.copy() for _ in neutral_frames]
    ws = [f.weights.copy() for f in neutral_frames]
    coef = np.zeros((k, 3))
    # rows (6, 3K): mean displacement and mean "torque" of the warp over the face
    ctr = n_g[front].mean(axis=0)
    phi_f = phi[front]  # (F, K)
    rel = n_g[front] - ctr
    rigid_t = np.kron(phi_f.mean(axis=0)[None], np.eye(3))  # (3, 3K)
    skew = np.zeros((len(front), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -rel[:, 2], rel[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = rel[:, 2], -rel[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -rel[:, 1], rel[:, 0]
    rigid_r = np.einsum("fij,fk->ikj", skew, phi_f).reshape(3, 3 * k) / len(front) / 50.0
    rigid = np.concatenate([rigid_t, rigid_r])
    rms_generic = float("nan")
    rig = generic
    for rnd in range(cfg.identity_rounds):
        # round 1: poses in order, each from a rigid ICP started at the previous frame's (the
        # ray fit alone, warm started, slid the face sideways instead of turning it when the
        # head had turned 5 deg between two frames, and the warp then baked a 20 deg turn
        # into the subject's neutral: the labels' eyes, brows and lips off their places on
        # the sim's own face, docs/labeller.md, 22 Dec); later rounds from each frame's own
        # pose of the round before (the previous frame's let the turn creep back in). The
        # ICP is a tracking step (``identity_icp_mm``, no 40 mm search stage): with it, the
        # generic face slid to other minima on a performed enrollment (5 deg of pitch, 3 mm,
        # one frame turned 42 deg the wrong way), and the warp learnt from those poses
        # (docs/labeller.md, session 5)
        for i, fr in enumerate(neutral_frames):
            if rnd == 0:
                w0 = ws[i - 1] if i else ws[0]
                p_start = (
                    poses[0]
                    if i == 0
                    else fitter.coarse_pose(fr.depth_mm, poses[i - 1], w0, cfg.identity_icp_mm)
                )
            else:
                w0, p_start = ws[i], poses[i]
            res = _fit_hold(fitter, fr, w0, p_start, cfg)
            poses[i], ws[i] = res.pose, res.weights
        h = np.eye(3 * k) * cfg.identity_ridge
        g = np.zeros(3 * k)
        sq, cnt = 0.0, 0
        for i, fr in enumerate(neutral_frames):
            got = _pairs(fitter, fr, ws[i], poses[i])
            if got is None:
                continue
            hits, m_head, r0 = got
            vids = fitter.faces[hits.tri]
            # d r / d c_k = sum_v bary_v phi_k(v) (R' m)
            basis = np.einsum("nv,nvk->nk", hits.bary, phi[vids])  # (N, K)
            a = (basis[:, :, None] * m_head[:, None, :]).reshape(len(r0), 3 * k)
            scale = 1000.0 / len(r0)
            h += scale * a.T @ a
            g += scale * a.T @ (-r0)
            sq += float(np.sum(r0**2))
            cnt += len(r0)
        if cnt == 0:
            raise PersonalizeError(
                "no face found in the neutral frames' depth",
                hint="Check that the subject sits 0.4-1.2 m in front of the camera.",
            )
        if rnd == 0:
            rms_generic = float(np.sqrt(sq / cnt))
        # the warp must not move the face rigidly (a pose would absorb it and the head frame
        # would drift): its mean displacement and mean rotation over the face are held at 0
        h += cfg.identity_rigid_weight * (rigid.T @ rigid)
        g -= cfg.identity_rigid_weight * (rigid.T @ (rigid @ coef.reshape(-1)))
        g -= cfg.identity_ridge * coef.reshape(-1)  # the ridge is on the warp, not the step
        coef = coef + np.linalg.solve(h, g).reshape(k, 3)
        neutral = n_g + phi @ coef
        # identity shapes change the deltas too (step 2), done at the end; here the neutral
        rig = _rig_with(generic, neutral, d_g, centres, np.full(k, sig), coef, name, {})
        fitter = FrameFitter(rig, calibration, cfg.fit)
        say(f"identity round {rnd + 1}: RMS {np.sqrt(sq / cnt):.2f} mm")

    # ---- 1b. detail ----------------------------------------------------------------------
    if cfg.detail_rounds > 0:
        neutral = _fit_detail(rig, fitter, neutral_frames, poses, ws, cfg, say)
        rig = _rig_with(generic, neutral, d_g, centres, np.full(k, sig), coef, name, {})

    # ---- 2. deformation transfer -------------------------------------------------------------
    # J = I + sum_k c_k grad(phi_k)^T, grad(phi_k) = -phi_k (n - c_k) / sigma^2
    diff = n_g[:, None, :] - centres[None]  # (V, K, 3)
    grad = -(phi[:, :, None] * diff) / sig**2  # (V, K, 3)
    jac = np.eye(3)[None] + np.einsum("kc,vkd->vcd", coef, grad)  # (V, 3, 3)
    d_t = np.einsum("vcd,svd->svc", jac, d_g)
    d_t[INDEX["mouthClose"]] = close_lips_delta(d_t[INDEX["jawOpen"]])
    rig = _rig_with(generic, neutral, d_t, centres, np.full(k, sig), coef, name, {})
    rms_neutral = _neutral_rms(rig, calibration, cfg, neutral_frames, poses, ws)

    # ---- 3. expression refinement ---------------------------------------------------------
    rms_transferred = float("nan")
    rms_refined = float("nan")
    if expr_frames:
        rig, rms_transferred, rms_refined = _refine_expressions(
            rig, generic, expr_frames, calibration, cfg, poses[-1], say
        )
    # ---- 4. jaw calibration ---------------------------------------------------------------
    jaw_gain = float("nan")
    if expr_frames and cfg.jaw_calibration_rounds > 0:
        rig, jaw_gain = calibrate_jaw(rig, expr_frames, calibration, cfg, poses[-1], say)
    # ---- 5. jaw map -----------------------------------------------------------------------
    if cfg.jaw_map and expr_frames:
        rig = fit_rig_jaw_map(rig, frames, calibration, poses[0], say)
    # ---- 6. label map ---------------------------------------------------------------------
    map_err = (float("nan"), float("nan"))
    if cfg.label_map and expr_frames:
        rig, map_err = fit_rig_label_map(
            rig, frames if map_frames is None else map_frames, calibration, poses[0],
            cfg.label_map_ridge, say,
        )  # fmt: skip
    report = PersonalizeReport(
        neutral_frames=len(neutral_frames),
        expression_frames=len(expr_frames),
        neutral_rms_generic_mm=rms_generic,
        neutral_rms_mm=rms_neutral,
        expression_rms_transferred_mm=rms_transferred,
        expression_rms_mm=rms_refined,
        jaw_gain=jaw_gain,
        jaw_map_knots=len(rig.jaw_map),
        label_map_before=map_err[0],
        label_map_after=map_err[1],
        seconds=time.perf_counter() - t_start,
    )
    prov = {
        "generator": "fitting.personalize.personalize",
        "base": generic.name,
        "config": {k_: getattr(cfg, k_) for k_ in cfg.__dataclass_fields__ if k_ != "fit"},
        "residuals": report.as_dict(),
        "jaw_map": rig.jaw_map.tolist(),
        **(provenance or {}),
    }
    final = _rig_with(generic, rig.neutral_mm, rig.deltas_mm, centres, np.full(k, sig), coef,
                      name, prov, rig.jaw_map, rig.label_map)  # fmt: skip
    return final, report


def _graph_laplacian(n_vertices: int, faces: npt.NDArray[np.int64]):  # type: ignore[no-untyped-def]
    import scipy.sparse as sp

    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices,) * 2)
    adj = (adj + adj.T).tocsr()
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return sp.diags(deg) - adj


def _fit_detail(
    rig: FaceRig,
    fitter: FrameFitter,
    frames: Sequence[EnrollFrame],
    poses: list[F64],
    ws: list[F64],
    cfg: PersonalizeConfig,
    say: Callable[[str], None],
) -> F64:
    """Step 1b: the neutral's detail the warp is too coarse for (a lip's, a lid's, a
    chin's own shape): each vertex moved along its normal, ``n'_v = n_v + s_v N_v``, from
    the neutral frames' point-to-plane rows, with a membrane (graph Laplacian,
    ``detail_smooth``) and a ridge (``detail_ridge``) so that a vertex the depth does not
    see stays where the warp put it. Without it the labeller explained the sim's own
    lips and chin with expressions: mouthClose 0.44 against 0.02 true, mouthShrugLower,
    mouthRollLower 0.12-0.15 where the subject did none (docs/labeller.md, 22 Dec)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    neutral = np.asarray(rig.neutral_mm, dtype=np.float64).copy()
    n_v = len(neutral)
    lap = _graph_laplacian(n_v, np.asarray(rig.faces, dtype=np.int64))
    reg = cfg.detail_smooth * (lap.T @ lap) + cfg.detail_ridge * sp.identity(n_v)
    for rnd in range(cfg.detail_rounds):
        normals = rig.vertex_normals(neutral)
        rows, cols, vals, rhs = [], [], [], []
        sq, cnt, off = 0.0, 0, 0
        for i, fr in enumerate(frames):
            res = _fit_hold(fitter, fr, ws[i], poses[i], cfg)
            poses[i], ws[i] = res.pose, res.weights
            got = _pairs(fitter, fr, ws[i], poses[i])
            if got is None:
                continue
            hits, m_head, r0 = got
            vids = fitter.faces[hits.tri]  # (N, 3)
            scale = np.sqrt(1000.0 / len(r0))
            coef = hits.bary * np.einsum("nvc,nc->nv", normals[vids], m_head) * scale
            rows.append(np.repeat(np.arange(off, off + len(r0)), 3))
            cols.append(vids.reshape(-1))
            vals.append(coef.reshape(-1))
            rhs.append(-r0 * scale)
            off += len(r0)
            sq += float(np.sum(r0**2))
            cnt += len(r0)
        if cnt == 0:
            return neutral
        a = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(off, n_v)
        )
        step = spla.spsolve((a.T @ a + reg).tocsc(), a.T @ np.concatenate(rhs))
        step = np.clip(step, -cfg.detail_max_mm, cfg.detail_max_mm)
        neutral += normals * step[:, None]
        say(f"detail round {rnd + 1}: RMS {np.sqrt(sq / cnt):.2f} mm before, "
            f"vertices moved up to {np.abs(step).max():.1f} mm")  # fmt: skip
        fitter = FrameFitter(
            _rig_with(rig, neutral, np.asarray(rig.deltas_mm, np.float64), rig.warp_centres_mm,
                      rig.warp_sigmas_mm, rig.warp_vectors_mm, rig.name, {}),
            fitter.calibration, cfg.fit,
        )  # fmt: skip
    return neutral


def _neutral_rms(
    rig: FaceRig,
    calibration: CameraCalibration,
    cfg: PersonalizeConfig,
    frames: Sequence[EnrollFrame],
    poses: list[F64],
    ws: list[F64],
) -> float:
    fitter = FrameFitter(rig, calibration, cfg.fit)
    sq, cnt = 0.0, 0
    for i, fr in enumerate(frames):
        res = _fit_hold(fitter, fr, ws[i], poses[i], cfg)
        poses[i], ws[i] = res.pose, res.weights
        got = _pairs(fitter, fr, ws[i], poses[i])
        if got is not None:
            sq += float(np.sum(got[2] ** 2))
            cnt += len(got[2])
    return float(np.sqrt(sq / max(cnt, 1)))


def _refine_expressions(
    rig: FaceRig,
    generic: FaceRig,
    frames: Sequence[EnrollFrame],
    calibration: CameraCalibration,
    cfg: PersonalizeConfig,
    pose_start: F64,
    say: Callable[[str], None],
) -> tuple[FaceRig, float, float]:
    """Step 3: per-shape gain fields and turns from the prompted holds."""
    neutral = np.asarray(rig.neutral_mm, dtype=np.float64)
    d_t = np.asarray(rig.deltas_mm, dtype=np.float64)
    transferred = rig
    # per-vertex scalar basis of the gain field: 1, tanh(x/20), coarse gaussians
    face = neutral[:, 2] < -20.0
    cj = _grid_centres(neutral[face], cfg.expression_field_sigma_mm * 1.2)
    psi = _gauss(neutral, cj, cfg.expression_field_sigma_mm)
    parts = [np.ones((len(neutral), 1))]
    if cfg.expression_asymmetry:
        parts.append(np.tanh(neutral[:, :1] / 20.0))
    if cfg.expression_field:
        parts.append(psi)
    basis = np.concatenate(parts, axis=1)  # (V, B)
    nb = basis.shape[1]
    per = nb + (3 if cfg.expression_turn else 0)  # + rotation
    # not refined: gaze (paint), mouthClose (rebuilt from jawOpen), tongueOut (inside the
    # mouth, seen by few rays and confused with the lips: refining it made it fire on speech)
    skip = {*GAZE_SHAPES, INDEX["mouthClose"], INDEX["tongueOut"]}
    shapes = [s for s in range(N_BLENDSHAPES) if s not in skip]
    col = {s: i for i, s in enumerate(shapes)}
    n_unk = per * len(shapes)
    theta = np.zeros(n_unk)
    poses = [pose_start.copy() for _ in frames]
    ws = [f.weights.copy() for f in frames]
    rms_first = float("nan")
    rms_last = float("nan")
    for rnd in range(cfg.expression_rounds + 1):
        fitter = FrameFitter(rig, calibration, cfg.fit)
        prev_pose = pose_start
        for i, fr in enumerate(frames):
            # holds are seconds apart and the head turns meanwhile: a coarse rigid start
            # for every frame (a warm start from the previous hold can converge elsewhere)
            start = poses[i] if rnd else fitter.coarse_pose(fr.depth_mm, prev_pose, ws[i])
            res = _fit_hold(fitter, fr, ws[i], start, cfg)
            poses[i], ws[i] = res.pose, res.weights
            prev_pose = res.pose
        if cfg.hold_model == "float":
            # the prompted shapes at the prompt times each frame's achieved intensity, the
            # others refitted with them: the weights the deltas are refined under
            intensity = achieved_intensity(frames, ws, cfg)
            for i, fr in enumerate(frames):
                res = _fit_hold(fitter, fr, ws[i], poses[i], cfg, intensity=float(intensity[i]))
                poses[i], ws[i] = res.pose, res.weights
        h = np.zeros((n_unk, n_unk))
        g = np.zeros(n_unk)
        sq, cnt = 0.0, 0
        for i, fr in enumerate(frames):
            got = _pairs(fitter, fr, ws[i], poses[i], max_mm=cfg.expression_max_mm)
            if got is None:
                continue
            hits, mh, r0 = got
            if i % 2 == 1:
                # every other hold frame is held out: the refinement is judged on frames it
                # was not fitted to
                sq += float(np.sum(r0**2))
                cnt += len(r0)
                continue
            if rnd == cfg.expression_rounds:
                continue
            vids = fitter.faces[hits.tri]
            bary = hits.bary
            known = prompted_mask(fr)
            active = [s for s in shapes if ws[i][s] > 0.05 and known[s]]
            if not active:
                continue
            blocks = []
            for s in active:
                dv = np.asarray(rig.deltas_mm[s], dtype=np.float64)[vids]  # current (N, 3, 3)
                # gain rows: w_s sum_v b_v beta(v) (m . T_s(v)); T_s = the transferred delta
                tv = d_t[s][vids]
                proj = np.einsum("nvc,nc->nv", tv, mh)  # (N, 3)
                gain = ws[i][s] * np.einsum("nv,nv,nvb->nb", bary, proj, basis[vids])
                if cfg.expression_turn:
                    turn = ws[i][s] * np.einsum("nv,nvc->nc", bary, np.cross(tv, mh[:, None, :]))
                    gain = np.concatenate([gain, turn], axis=1)
                blocks.append((col[s], gain))
                del dv
            a = np.zeros((len(r0), n_unk))
            for c, blk in blocks:
                a[:, c * per : (c + 1) * per] = blk
            scale = 1000.0 / len(r0)
            # r(theta) = r0 + A (theta - theta_now): solve for theta directly
            h += scale * a.T @ a
            g += scale * a.T @ (a @ theta - r0)
        rms = float(np.sqrt(sq / max(cnt, 1)))
        if rnd == 0:
            rms_first = rms
        rms_last = rms
        say(f"expression round {rnd}: RMS {rms:.2f} mm")
        if rnd == cfg.expression_rounds:
            break
        # the ridge is relative to the data's own scale (per shape block), so it regularises
        # the same whatever the number of frames and pairs
        dh = np.diag(h).reshape(len(shapes), per)
        reg = cfg.expression_ridge * np.repeat(dh.mean(axis=1) + 1e-6, per)
        theta = np.linalg.solve(h + np.diag(reg), g)
        deltas = d_t.copy()
        for s in shapes:
            th = theta[col[s] * per : (col[s] + 1) * per]
            # a subject's shape differs from the generic one by tens of percent, not more
            gain = np.clip(basis @ th[:nb], -cfg.expression_max_gain, cfg.expression_max_gain)
            deltas[s] = d_t[s] * (1.0 + gain)[:, None]
            if cfg.expression_turn:
                turn = th[nb:]
                norm = float(np.linalg.norm(turn))
                if norm > cfg.expression_max_turn_rad:
                    turn = turn * (cfg.expression_max_turn_rad / norm)
                deltas[s] = deltas[s] + np.cross(turn, d_t[s])
        deltas[INDEX["mouthClose"]] = close_lips_delta(deltas[INDEX["jawOpen"]])
        rig = replace(rig, neutral_mm=neutral, deltas_mm=deltas.astype(np.float32))
    if not rms_last < (1.0 - cfg.expression_min_gain) * rms_first:
        # the corrections did not explain the holds better: keep the transferred deltas
        say("expression refinement did not lower the residual: kept the transferred deltas")
        return transferred, rms_first, rms_first
    return rig, rms_first, rms_last


def _free_jaw_readings(
    fitter: FrameFitter, frames: Sequence[EnrollFrame], poses: list[F64 | None], pose_start: F64
) -> F64:
    """The labeller's own reading of jawOpen on each frame: every weight free, three fits
    from the prompt; a frame without a pose in ``poses`` starts from a coarse rigid ICP at
    the previous frame's (``poses`` is updated with the fitted poses)."""
    fitted = np.zeros(len(frames))
    prev = pose_start
    for i, fr in enumerate(frames):
        start = poses[i]
        if start is None:
            start = fitter.coarse_pose(fr.depth_mm, prev, fr.weights)
        w, pose = fr.weights.copy(), start
        for _ in range(3):
            res = fitter.fit(w, pose, depth_mm=fr.depth_mm)
            w, pose = res.weights, res.pose
        poses[i] = prev = pose
        fitted[i] = float(w[INDEX["jawOpen"]])
    return fitted


def calibrate_jaw(
    rig: FaceRig,
    frames: Sequence[EnrollFrame],
    calibration: CameraCalibration,
    cfg: PersonalizeConfig,
    pose_start: F64,
    say: Callable[[str], None] = lambda _m: None,
    fit: FitConfig | None = None,
) -> tuple[FaceRig, float]:
    """Step 4: scale the jawOpen delta so that the labeller's own fit (all weights free,
    ``fit``: the labeller's default :class:`FitConfig` without gaze) of the holds where the
    jaw was prompted returns the prompted jawOpen; mouthClose is rebuilt from it.

    Why: the refined jawOpen still read 10-15% low on the holds and on speech alike (a
    gain: correlation 0.998 with the truth on sim takes), because the free fit shares the
    chin's motion with mouthLowerDown*/mouthRollLower, which the jaw hold also prompts.
    The holds are the only truth an enrollment has: with ``hold_model="float"`` each
    hold's plateau (the median of its frames' fitted jawOpen: a late start or an overshoot
    moves a few frames, not the median) is fitted against its prompt, with ``"locked"``
    every frame against the prompt (least squares either way); the gain is bounded by
    ``cfg.jaw_max_gain``. It is measured per subject on their own holds, not a constant
    calibrated on the sim. Returns the rig and the total scale applied.
    """
    jaw, close = INDEX["jawOpen"], INDEX["mouthClose"]
    holds = [f for f in frames if f.weights[jaw] >= 0.1]
    fit_cfg = fit or FitConfig(gaze=False)
    total = 1.0
    if not holds:
        return rig, float("nan")
    poses: list[F64 | None] = [None] * len(holds)
    for rnd in range(cfg.jaw_calibration_rounds):
        fitter = FrameFitter(rig, calibration, fit_cfg)
        num = den = 0.0
        fitted = _free_jaw_readings(fitter, holds, poses, pose_start)
        if cfg.hold_model == "float":
            # each hold's plateau (the median of its frames' readings: a late start or an
            # overshoot moves a few frames, not the median) against its prompt
            for seg in {f.segment for f in holds}:
                idx = [i for i, f in enumerate(holds) if f.segment == seg]
                p = float(holds[idx[0]].weights[jaw])
                num += len(idx) * float(np.median(fitted[idx])) * p
                den += len(idx) * p * p
        else:
            num = float(fitted @ np.array([f.weights[jaw] for f in holds]))
            den = float(sum(f.weights[jaw] ** 2 for f in holds))
        # fitted = gain * prompted: the delta is 1/gain too large, and scaling it by the
        # gain brings the fit to the prompt (the total scale stays within the bound)
        gain = num / den
        lo, hi = 1.0 - cfg.jaw_max_gain, 1.0 + cfg.jaw_max_gain
        step = float(np.clip(total * gain, lo, hi) / total)
        say(f"jaw calibration round {rnd + 1}: fitted/prompted jawOpen {gain:.3f}")
        deltas = np.asarray(rig.deltas_mm, dtype=np.float64).copy()
        deltas[jaw] *= step
        deltas[close] = close_lips_delta(deltas[jaw])
        total *= step
        rig = replace(rig, deltas_mm=deltas.astype(np.float32))
    return rig, total


def jaw_map_frames(frames: Sequence[EnrollFrame]) -> list[EnrollFrame]:
    """The frames step 5 reads: the neutral's (prompted jawOpen 0) and those of every hold
    whose largest prompted weight is jawOpen (the jaw holds; a funnel or a tongue-out opens
    the jaw too, but the lips' or tongue's shape moves the fit's jawOpen there)."""
    jaw = INDEX["jawOpen"]
    out = []
    for f in frames:
        known = f.weights * f.locked
        if f.segment == "neutral" or (known[jaw] > 0 and known[jaw] >= known.max()):
            out.append(f)
    return out


def fit_rig_jaw_map(
    rig: FaceRig,
    frames: Sequence[EnrollFrame],
    calibration: CameraCalibration,
    pose_start: F64,
    say: Callable[[str], None] = lambda _m: None,
    fit: FitConfig | None = None,
) -> FaceRig:
    """Step 5: ``rig`` with the jaw map of its own readings of the jaw holds.

    Each hold of :func:`jaw_map_frames` is read by the labeller's own fit (``fit``: the
    labeller's default without gaze, as in step 4); its plateau (the median of its frames'
    jawOpen: a late start or an overshoot moves a few frames, not the median) against its
    prompted jawOpen is one knot (:func:`fitting.jaw_map.fit_jaw_map`). Fewer than two
    openings, or readings out of order, leave ``rig`` without a map and say why.
    """
    from fitting.jaw_map import JawMapError, fit_jaw_map

    jaw = INDEX["jawOpen"]
    holds = jaw_map_frames(frames)
    fitter = FrameFitter(rig, calibration, fit or FitConfig(gaze=False))
    fitted = _free_jaw_readings(fitter, holds, [None] * len(holds), pose_start)
    plateau, prompt = [], []
    for seg in dict.fromkeys(f.segment for f in holds):
        idx = [i for i, f in enumerate(holds) if f.segment == seg]
        plateau.append(float(np.median(fitted[idx])))
        prompt.append(float(holds[idx[0]].weights[jaw]))
    try:
        knots = fit_jaw_map(plateau, prompt)
    except JawMapError as e:
        say(f"jaw map left out ({e}): labels' jawOpen as fitted")
        return rig
    say("jaw map (rig -> label jawOpen): "
        + ", ".join(f"{a:.3f} -> {b:.2f}" for a, b in knots))  # fmt: skip
    return replace(rig, jaw_map=knots)


def hold_readings(fitter: FrameFitter, frames: Sequence[EnrollFrame], pose_start: F64) -> F64:
    """The labeller's own reading (52 weights) of each frame, as it reads a take: every
    weight free, warm-started at the previous frame of the same hold (a hold's first frame
    from 0, fitted twice), each frame's pose from a rigid ICP at the previous frame's. Why
    the ICP: an enrollment's frames are up to a second apart with the head turning, and
    warm-started at the previous frame's pose alone a hold's readings drifted frame by
    frame (3 frames a hold: 0.05, 0.16, 0.29 off the jaw hold's prompt), the weights
    taking up what the pose had not followed."""
    out = np.zeros((len(frames), N_BLENDSHAPES))
    pose, w, seg = np.asarray(pose_start, dtype=np.float64), np.zeros(N_BLENDSHAPES), None
    for i, fr in enumerate(frames):
        fits = 1
        if fr.segment != seg:
            w, seg, fits = np.zeros(N_BLENDSHAPES), fr.segment, 2
        pose = fitter.coarse_pose(fr.depth_mm, pose, w, (15.0, 6.0))
        for _ in range(fits):
            res = fitter.fit(w, pose, depth_mm=fr.depth_mm)
            w, pose = res.weights, res.pose
        out[i] = w
    return out


def fit_rig_label_map(
    rig: FaceRig,
    frames: Sequence[EnrollFrame],
    calibration: CameraCalibration,
    pose_start: F64,
    ridge: float = 1.0,
    say: Callable[[str], None] = lambda _m: None,
    fit: FitConfig | None = None,
) -> tuple[FaceRig, tuple[float, float]]:
    """Step 6: ``rig`` with the label map (:mod:`fitting.label_map`) of its own readings of
    every hold frame (``fit``: the labeller's default without gaze, as in steps 4-5; the jaw
    map applied, as the labeller applies it) against the prompts. Returns the rig and the
    hold frames' mean error over the mapped shapes before and after the map (a map the
    readings cannot make, e.g. a frame the fit lost, leaves ``rig`` without one and says
    why)."""
    from fitting.jaw_map import apply_jaw_map
    from fitting.label_map import OUTPUTS, LabelMapError, apply_label_map, fit_label_map

    t0 = time.perf_counter()
    fitter = FrameFitter(rig, calibration, fit or FitConfig(gaze=False))
    read = apply_jaw_map(rig.jaw_map, hold_readings(fitter, frames, pose_start))
    prompts = np.array([f.weights for f in frames])
    known = np.array([f.locked for f in frames])
    try:
        m = fit_label_map(read, prompts, known, ridge)
    except LabelMapError as e:
        say(f"label map left out ({e}): labels as fitted")
        return rig, (float("nan"), float("nan"))
    out = list(OUTPUTS)
    sel = known[:, out]

    def err(w: npt.ArrayLike) -> float:
        return float(np.abs(np.asarray(w, dtype=np.float64)[:, out] - prompts[:, out])[sel].mean())

    before, after = err(read), err(apply_label_map(m, read))
    say(f"label map: the holds read {before:.3f} off their prompts, {after:.3f} through it"
        f" ({len(frames)} frames, {time.perf_counter() - t0:.0f} s)")  # fmt: skip
    return replace(rig, label_map=m), (before, after)


def locked_for(weights: dict[str, float]) -> tuple[F64, npt.NDArray[np.bool_]]:
    """The 52 weights of a prompted expression and which of them are known: every shape but
    the blinks and the gaze (which the subject does on their own) is the prompt's (0 if not
    named)."""
    w = np.zeros(N_BLENDSHAPES)
    for k, v in weights.items():
        w[INDEX[k]] = v
    locked = np.ones(N_BLENDSHAPES, dtype=bool)
    for s in (*GAZE_SHAPES, *BLINK_SHAPES):
        if w[s] == 0.0:
            locked[s] = False
    return w, locked
