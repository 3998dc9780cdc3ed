"""The offline labeller (paper §3): a recorded take in, ``<take>.labels.mcap`` out.

Per depth frame: the frame fit (:mod:`fitting.frame_fit`: ray-cast point-to-plane ICP with
the blendshapes inside, the iris for gaze), warm-started from the previous depth frame.
The first frame, and any frame after the track was lost (quality gate failed on fitness),
starts from a coarse rigid ICP (from a PnP of the landmarks when a landmark source runs).

RGB frames without their own depth frame (60 fps colour, 30 fps depth) are labelled from
their two neighbouring depth fits: weights interpolated linearly and the pose by slerp and
lerp at the frame's host time; then, where a landmark source ran, a landmark fit with the
interpolation as a strong prior (the source's per-landmark bias, measured on the take's
trusted depth frames, is removed first); the gaze is measured on the frame itself. Their
``source`` says so: ``interp(d12,d13)+landmarks+gaze``.

Resumable: after every ``chunk_frames`` RGB frames the labels so far go to
``<take>.labels.progress.npz``; a rerun continues from there. The labels file appears under
its final name only when complete; a complete one is kept unless ``force``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.errors import AvrigError
from fitting.arkit import INDEX, N_BLENDSHAPES
from fitting.av_offset import AvOffsetConfig
from fitting.frame_fit import FitConfig, FitResult, FrameFitter
from fitting.geometry import axis_angle_to_matrix, project
from fitting.labels import FrameLabel, LabelsWriter, labels_path
from fitting.rig import FaceRig

log = logging.getLogger(__name__)
F64 = npt.NDArray[np.float64]
LANDMARK_SOURCES = ("auto", "mediapipe", "none")


class LabelError(AvrigError):
    """A take cannot be labelled (no depth, no calibration, no rig)."""


@dataclass(frozen=True)
class LabelConfig:
    """How a take is labelled.

    ``landmarks``: ``auto`` uses MediaPipe's Face Landmarker when it is installed and its
    model is found, else none; ``mediapipe`` requires it; ``none`` labels from depth (and
    the colour image for gaze) alone. ``av``: the A/V offset check from bilabial releases
    (see :mod:`fitting.av_offset`).
    """

    fit: FitConfig = field(default_factory=FitConfig)
    landmarks: str = "auto"
    landmark_model: str | None = None
    chunk_frames: int = 300
    av_check: bool = True
    av: AvOffsetConfig = field(default_factory=AvOffsetConfig)
    interp_prior_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.landmarks not in LANDMARK_SOURCES:
            raise ValueError(f"landmarks must be one of {LANDMARK_SOURCES}")
        if self.chunk_frames < 10:
            raise ValueError("chunk_frames must be >= 10")


@dataclass(frozen=True)
class LabelResult:
    path: Path
    frames: int
    trusted: int
    depth_frames: int
    landmark_source: str
    av_offset: dict[str, Any] | None
    skipped: bool = False  # an existing complete file was kept


def progress_path(take: str | os.PathLike[str]) -> Path:
    lp = labels_path(take)
    return lp.with_name(lp.name.replace(".labels.mcap", ".labels.progress.npz"))


def _open_landmarks(cfg: LabelConfig) -> tuple[Any, str]:
    if cfg.landmarks == "none":
        return None, "none"
    try:
        from fitting.landmarks import MediaPipeLandmarks

        return MediaPipeLandmarks(cfg.landmark_model, video=True), "mediapipe"
    except (AvrigError, ImportError) as e:
        if cfg.landmarks == "mediapipe":
            raise
        log.info("no landmark source (%s): labelling from depth alone", e)
        return None, "none"


def _interp_pose(p0: F64, p1: F64, f: float) -> F64:
    from scipy.spatial.transform import Rotation, Slerp

    rots = Rotation.from_rotvec(np.stack([p0[:3], p1[:3]]))
    r = Slerp([0.0, 1.0], rots)([f]).as_rotvec()[0]
    return np.concatenate([r, (1 - f) * p0[3:] + f * p1[3:]])


def _pnp_pose(fitter: FrameFitter, lm: F64) -> F64 | None:
    import cv2

    ok, rvec, tvec = cv2.solvePnP(
        fitter.lm_neutral, lm.astype(np.float64), fitter.calibration.K, None,
        flags=cv2.SOLVEPNP_EPNP,
    )  # fmt: skip
    if not ok or not np.isfinite(tvec).all() or tvec[2, 0] <= 100:
        return None
    return np.concatenate([rvec.ravel(), tvec.ravel()])


def label_take(
    take: str | os.PathLike[str],
    rig: FaceRig,
    cfg: LabelConfig | None = None,
    *,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
    software_version: str = "",
) -> LabelResult:
    """Label one take (see the module docstring).

    ``progress(done, total)`` is called as RGB frames are labelled.

    Raises:
        LabelError: the take has no depth stream, no calibration or no RGB frames.
        fitting.landmarks.LandmarkError: ``landmarks="mediapipe"`` without its model.
    """
    from sync.session_reader import SessionReader

    cfg = cfg or LabelConfig()
    take = Path(take)
    out = labels_path(take)
    if out.exists() and not force:
        from fitting.labels import read_labels

        lab = read_labels(out)
        meta = lab.metadata
        av = json.loads(meta["av_offset"]) if "av_offset" in meta else None
        return LabelResult(out, len(lab), int(lab.trusted.sum()), int(meta.get("depth_frames", 0)),
                           meta.get("landmark_source", ""), av, skipped=True)  # fmt: skip
    with SessionReader(take) as reader:
        info = reader.info
        topics = reader.topics()
        if "/depth" not in topics:
            raise LabelError(
                f"{take} has no /depth stream: the labeller fits depth",
                hint="Record with a depth camera (avrig record --backend oak|sim).",
            )
        if info.calibration is None:
            raise LabelError(f"{take} has no /calibration", hint="Re-record the take.")
        cal = info.calibration
        # pass 1: the frame index (times and sequence numbers), no images decoded
        rgb_t: list[int] = []
        rgb_seq: list[int] = []
        depth_t: list[int] = []
        for _schema, channel, msg in reader.raw_messages(["/rgb", "/depth"]):
            if channel.topic == "/rgb":
                rgb_t.append(msg.log_time)
                rgb_seq.append(msg.sequence)
            else:
                depth_t.append(msg.log_time)
        if not rgb_t:
            raise LabelError(f"{take} has no RGB frames", hint="Check the take with avrig inspect.")
        if not depth_t:
            raise LabelError(
                f"{take} has no depth frames", hint="Check the take with avrig inspect."
            )
        rgb_t_a = np.array(rgb_t, dtype=np.int64)
        depth_t_a = np.array(depth_t, dtype=np.int64)
        period = float(np.median(np.diff(rgb_t_a))) if len(rgb_t_a) > 1 else 1e9 / 30
        # each depth frame pairs with the RGB frame nearest in host time (same instant on
        # a synced OAK; the sim renders depth with every n-th RGB frame)
        nearest = np.clip(np.searchsorted(rgb_t_a, depth_t_a), 0, len(rgb_t_a) - 1)
        prev = np.clip(nearest - 1, 0, len(rgb_t_a) - 1)
        pick = np.where(
            np.abs(rgb_t_a[prev] - depth_t_a) < np.abs(rgb_t_a[nearest] - depth_t_a), prev, nearest
        )
        paired = np.abs(rgb_t_a[pick] - depth_t_a) < period / 2
        depth_of_rgb = np.full(len(rgb_t_a), -1, dtype=np.int64)
        depth_of_rgb[pick[paired]] = np.nonzero(paired)[0]
        n = len(rgb_t_a)
        # state (resumable)
        W = np.zeros((n, N_BLENDSHAPES), dtype=np.float32)
        P = np.zeros((n, 6))
        LM = np.full((n, 68, 2), np.nan)
        Q = np.full((n, 3), np.nan)  # fitness, rmse, landmark px
        trusted = np.zeros(n, dtype=bool)
        done = np.zeros(n, dtype=bool)
        sources = [""] * n
        reasons = [""] * n
        obs_lm = np.full((n, 68, 2), np.nan)
        prog = progress_path(take)
        start_i = 0
        if prog.exists() and not force:
            try:
                with np.load(prog, allow_pickle=False) as z:
                    if int(z["n"]) == n:
                        W, P, LM, Q = z["W"], z["P"], z["LM"], z["Q"]
                        trusted, done = z["trusted"], z["done"]
                        obs_lm = z["obs_lm"]
                        sources = list(json.loads(str(z["sources"])))
                        reasons = list(json.loads(str(z["reasons"])))
                        start_i = int(z["next"])
            except (OSError, KeyError, ValueError):
                start_i = 0
        fitter = FrameFitter(rig, cal, _fit_for_depth_rate(cfg.fit, depth_t_a))
        lm_src, lm_name = _open_landmarks(cfg)
        try:
            _run_fits(reader, fitter, cfg, lm_src, rgb_t_a, depth_of_rgb, start_i, n,
                      W, P, LM, Q, trusted, done, sources, reasons, obs_lm, prog, progress)  # fmt: skip
        finally:
            if lm_src is not None:
                lm_src.close()
        av = None
        if cfg.av_check and "/audio" in topics:
            av = _av_check(reader, info, rgb_t_a, W, trusted, cfg.av)
    meta = {
        "take": str(take.name),
        "rig": rig.name,
        "rig_provenance": rig.provenance[:4000],
        "landmark_source": lm_name,
        "software_version": software_version,
        "frames": str(n),
        "depth_frames": str(int((depth_of_rgb >= 0).sum())),
        "trusted": str(int(trusted.sum())),
        "fit_config": json.dumps(_cfg_dict(dataclasses.replace(cfg, fit=fitter.cfg))),
        "interpolation": "RGB frames without depth: weights linear, pose slerp+lerp between "
        "the neighbouring depth fits, then a landmark fit with that prior; gaze from the frame",
    }
    if av is not None:
        meta["av_offset"] = json.dumps(av)
    writer = LabelsWriter(out, meta)
    try:
        for i in range(n):
            writer.write(FrameLabel(
                t_host_ns=int(rgb_t_a[i]), rgb_seq=int(rgb_seq[i]), blendshapes=W[i],
                head_pose=P[i], landmarks_px=LM[i], trusted=bool(trusted[i]), reason=reasons[i],
                icp_fitness=float(Q[i, 0]), icp_rmse_mm=float(Q[i, 1]),
                landmark_px=float(Q[i, 2]), source=sources[i],
                depth_seq=int(depth_of_rgb[i]),
            ))  # fmt: skip
        writer.close()
    except BaseException:
        writer.abort()
        raise
    prog.unlink(missing_ok=True)
    return LabelResult(out, n, int(trusted.sum()), int((depth_of_rgb >= 0).sum()), lm_name, av)


def _cfg_dict(cfg: LabelConfig) -> dict[str, Any]:
    import dataclasses

    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def _run_fits(
    reader: Any,
    fitter: FrameFitter,
    cfg: LabelConfig,
    lm_src: Any,
    rgb_t: npt.NDArray[np.int64],
    depth_of_rgb: npt.NDArray[np.int64],
    start_i: int,
    n: int,
    W: npt.NDArray[np.float32],
    P: F64,
    LM: F64,
    Q: F64,
    trusted: npt.NDArray[np.bool_],
    done: npt.NDArray[np.bool_],
    sources: list[str],
    reasons: list[str],
    obs_lm: F64,
    prog: Path,
    progress: Callable[[int, int], None] | None,
) -> None:
    """Fit every RGB frame from ``start_i`` on, in chunks of ``cfg.chunk_frames``."""
    from capture.messages import DepthFrame, VideoFrame

    depth_idx = np.nonzero(depth_of_rgb >= 0)[0]
    # warm start: the last fitted depth frame before start_i
    before = depth_idx[depth_idx < start_i]
    have_prev = len(before) > 0 and done[before[-1]] and trusted[before[-1]]
    w_prev = W[before[-1]].astype(np.float64) if have_prev else np.zeros(N_BLENDSHAPES)
    p_prev = P[before[-1]].copy() if have_prev else None
    pending: list[tuple[int, npt.NDArray[np.uint8] | None]] = []  # RGB-only frames awaiting
    images: dict[int, npt.NDArray[np.uint8]] = {}
    depths: dict[int, npt.NDArray[np.uint16]] = {}
    t_index = {int(t): i for i, t in enumerate(rgb_t)}
    chunk = cfg.chunk_frames
    i0 = start_i
    while i0 < n:
        i1 = min(n, i0 + chunk)
        t_lo = int(rgb_t[i0]) - 20_000_000
        t_hi = int(rgb_t[i1 - 1]) + 20_000_000
        for rec in reader.messages(["/rgb", "/depth"], start_ns=t_lo, end_ns=t_hi):
            m = rec.message
            if isinstance(m, VideoFrame):
                i = t_index.get(rec.t_host_ns)
                if i is not None and i0 <= i < i1:
                    images[i] = m.bgr()
            elif isinstance(m, DepthFrame):
                j = np.nonzero(depth_of_rgb >= 0)[0]
                # the RGB frame this depth frame was paired with, by time
                k = int(np.argmin(np.abs(rgb_t[j] - rec.t_host_ns)))
                i = int(j[k])
                if i0 <= i < i1:
                    depths[i] = m.depth_mm
        for i in range(i0, i1):
            bgr = images.pop(i, None)
            lm = None
            if lm_src is not None and bgr is not None:
                det = lm_src.detect(bgr, int(rgb_t[i] // 1_000_000))
                if det is not None:
                    lm = np.asarray(det.points_px, dtype=np.float64)
                    obs_lm[i] = lm
            if depth_of_rgb[i] < 0:
                pending.append((i, bgr))
                continue
            d = depths.pop(i, None)
            if d is None:
                _flag(i, "depth frame missing from the file", W, P, Q, trusted, done,
                      sources, reasons)  # fmt: skip
                continue
            res = _fit_depth_frame(fitter, d, bgr, lm, w_prev, p_prev)
            _store(i, res, fitter, W, P, LM, Q, trusted, done, sources, reasons, lm)
            sources[i] = f"{res.source} (d{int(depth_of_rgb[i])})"
            if res.quality.trusted:
                w_prev, p_prev = res.weights, res.pose
            elif not res.quality.fitness >= fitter.cfg.gate_min_fitness:
                p_prev = None  # lost: re-acquire from scratch
            # the RGB-only frames before this depth frame can be labelled now
            _label_between(fitter, cfg, pending, i, depth_of_rgb, rgb_t, W, P, LM, Q,
                           trusted, done, sources, reasons, obs_lm)  # fmt: skip
            pending = []
            if progress is not None:
                progress(int(done.sum()), n)
        i0 = i1
        _save_progress(prog, n, i0 if not pending else pending[0][0], W, P, LM, Q, trusted,
                       done, sources, reasons, obs_lm)  # fmt: skip
    # frames after the last depth frame: hold the last fit
    _label_between(fitter, cfg, pending, None, depth_of_rgb, rgb_t, W, P, LM, Q, trusted, done,
                   sources, reasons, obs_lm)  # fmt: skip
    if progress is not None:
        progress(int(done.sum()), n)


def _fit_for_depth_rate(fit: FitConfig, depth_t_ns: npt.NDArray[np.int64]) -> FitConfig:
    """``fit`` with its Gauss-Newton iterations scaled by the depth frame interval over 30 fps
    (the rate its defaults are set for), at most 3x.

    Why: each depth fit is warm-started from the previous depth frame, and a robust step
    covers only part of a large change (pairs beyond ``robust_mm`` are down-weighted), so
    at 15 fps depth 4 iterations stopped short and the lips lagged the truth by 10-17 ms
    (jawOpen - mouthClose, sim takes of ``avrig demo``), which the A/V check read as audio
    12-14 ms early; 8 iterations: -1 ms, and the opening's RMS error 0.092 -> 0.018."""
    if len(depth_t_ns) < 2:
        return fit
    period_ns = float(np.median(np.diff(depth_t_ns)))
    k = int(np.clip(round(period_ns * 30.0 / 1e9), 1, 3))
    return fit if k == 1 else dataclasses.replace(fit, iterations=fit.iterations * k)


def _fit_depth_frame(
    fitter: FrameFitter,
    depth: npt.NDArray[np.uint16],
    bgr: npt.NDArray[np.uint8] | None,
    lm: F64 | None,
    w_prev: F64,
    p_prev: F64 | None,
) -> FitResult:
    if p_prev is None:
        guess = _pnp_pose(fitter, lm) if lm is not None else None
        if guess is None:
            guess = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 600.0])
        p_prev = fitter.coarse_pose(depth, guess, np.zeros(N_BLENDSHAPES))
        w_prev = np.zeros(N_BLENDSHAPES)
    return fitter.fit(w_prev, p_prev, depth_mm=depth, landmarks_px=lm, bgr=bgr)


def _store(i: int, res: FitResult, fitter: FrameFitter, W, P, LM, Q, trusted, done, sources,
           reasons, lm) -> None:  # fmt: skip
    W[i] = res.weights
    P[i] = res.pose
    rot = axis_angle_to_matrix(res.pose[:3])
    head = fitter.lm_neutral + np.einsum("s,slk->lk", res.weights, fitter.lm_deltas)
    LM[i] = project(head @ rot.T + res.pose[3:], fitter.calibration)
    Q[i] = (res.quality.fitness, res.quality.rmse_mm, res.quality.landmark_px)
    trusted[i] = res.quality.trusted
    reasons[i] = res.quality.reason
    sources[i] = res.source
    done[i] = True


def _flag(i: int, reason: str, W, P, Q, trusted, done, sources, reasons) -> None:
    W[i] = 0.0
    P[i] = np.nan
    Q[i] = np.nan
    trusted[i] = False
    reasons[i] = reason
    sources[i] = "none"
    done[i] = True


def _label_between(
    fitter: FrameFitter,
    cfg: LabelConfig,
    pending: list[tuple[int, npt.NDArray[np.uint8] | None]],
    right: int | None,
    depth_of_rgb: npt.NDArray[np.int64],
    rgb_t: npt.NDArray[np.int64],
    W, P, LM, Q, trusted, done, sources, reasons, obs_lm,
) -> None:  # fmt: skip
    """RGB frames between two depth fits: interpolation, then landmarks and gaze."""
    if not pending:
        return
    left_candidates = [j for j in range(pending[0][0] - 1, -1, -1) if depth_of_rgb[j] >= 0]
    left = left_candidates[0] if left_candidates else None
    bias = _landmark_bias(obs_lm, LM, trusted, depth_of_rgb)
    for i, bgr in pending:
        ends = [e for e in (left, right) if e is not None and done[e] and trusted[e]]
        if not ends:
            _flag(i, "no trusted depth fit on either side", W, P, Q, trusted, done, sources,
                  reasons)  # fmt: skip
            continue
        if len(ends) == 2:
            a, b = ends
            f = float((rgb_t[i] - rgb_t[a]) / max(rgb_t[b] - rgb_t[a], 1))
            w = (1 - f) * W[a].astype(np.float64) + f * W[b].astype(np.float64)
            pose = _interp_pose(P[a], P[b], f)
            src = f"interp(d{depth_of_rgb[a]},d{depth_of_rgb[b]})"
            w = _seal_between(fitter, bgr, w, pose, W[a], W[b])
        else:
            a = ends[0]
            w, pose = W[a].astype(np.float64), P[a].copy()
            src = f"hold(d{depth_of_rgb[a]})"
        lm = obs_lm[i] if np.isfinite(obs_lm[i]).all() else None
        if lm is not None:
            lm_c = lm - np.nan_to_num(bias)
            res = fitter.fit(w, pose, landmarks_px=lm_c, prior=w,
                             prior_weight=cfg.interp_prior_weight, bgr=bgr)  # fmt: skip
            res = FitResult(res.weights, res.pose, res.quality, src + "+" + res.source)
        else:
            wg = (
                fitter.estimate_gaze(bgr, w, pose)
                if (bgr is not None and fitter.cfg.gaze)
                else None
            )
            q = fitter.quality(w, pose, (np.nan, np.nan, 0), None, had_depth=False)
            res = FitResult(
                w if wg is None else wg, pose, q, src + ("+gaze" if wg is not None else "")
            )
        _store(i, res, fitter, W, P, LM, Q, trusted, done, sources, reasons, lm)


def _seal_between(
    fitter: FrameFitter, bgr: npt.NDArray[np.uint8] | None, w: F64, pose: F64, wa, wb
) -> F64:
    """Between a depth frame with the lips sealed and one with them parted, the linear
    interpolation parts them halfway; the colour image says which it is
    (:meth:`FrameFitter.lips_sealed_in_image`), and sealed lips get ``mouthClose =
    jawOpen``."""
    j, c = INDEX["jawOpen"], INDEX["mouthClose"]
    open_a, open_b = float(wa[j] - wa[c]), float(wb[j] - wb[c])
    if bgr is None or w[j] - w[c] <= 0.02 or min(open_a, open_b) > 0.02:
        return w
    sealed = w.copy()
    sealed[c] = sealed[j]
    return sealed if fitter.lips_sealed_in_image(bgr, w, sealed, pose) else w


def _landmark_bias(obs_lm: F64, LM: F64, trusted, depth_of_rgb) -> F64:
    """Per-landmark median offset of the source from the fitted rig on trusted depth frames
    (a detector's landmarks sit a little off the rig's landmark vertices, consistently)."""
    sel = trusted & (depth_of_rgb >= 0) & np.isfinite(obs_lm).all(axis=(1, 2))
    if sel.sum() < 3:
        return np.zeros((68, 2))
    return np.median(obs_lm[sel] - LM[sel], axis=0)


def _save_progress(prog: Path, n: int, nxt: int, W, P, LM, Q, trusted, done, sources, reasons,
                   obs_lm) -> None:  # fmt: skip
    tmp = prog.with_name(prog.name + ".tmp.npz")
    np.savez(tmp, n=np.int64(n), next=np.int64(nxt), W=W, P=P, LM=LM, Q=Q, trusted=trusted,
             done=done, sources=np.str_(json.dumps(sources)), reasons=np.str_(json.dumps(reasons)),
             obs_lm=obs_lm)  # fmt: skip
    os.replace(tmp, prog)


def _av_check(
    reader: Any, info: Any, rgb_t, W, trusted, cfg: AvOffsetConfig
) -> dict[str, Any] | None:
    """The A/V offset of the take from its labels and audio (see fitting.av_offset)."""
    from capture.messages import AudioBlock
    from fitting.av_offset import estimate_av_offset, lip_gap
    from sync.clock import ClockModel, audio_sample_time

    clock = info.clocks.get("audio")
    take_audio = reader.take_audio()  # one sample timeline across a reopened microphone
    blocks = [(t, b) for t, b in take_audio.blocks if isinstance(b, AudioBlock)]
    if not blocks:
        return None
    rate = blocks[0][1].rate_hz
    samples = np.concatenate([b.samples for _, b in blocks])
    first = np.concatenate([b.first_sample + np.arange(len(b.samples)) for _, b in blocks])
    model = take_audio.model
    if model is None and isinstance(clock, dict):
        try:
            model = ClockModel.from_dict(clock)
        except (ValueError, KeyError, TypeError):
            model = None
    if model is not None:
        t_ns = np.asarray(audio_sample_time(model, first), dtype=np.float64)
    else:  # no fitted model: each block's log time (host time of its first sample)
        t_ns = np.concatenate([t + np.arange(len(b.samples)) * 1e9 / rate for t, b in blocks])
    ok = trusted & np.isfinite(W).all(axis=1)
    res = estimate_av_offset(rgb_t[ok].astype(np.float64), lip_gap(W[ok]), samples, t_ns, rate,
                             cfg)  # fmt: skip
    d = res.as_dict()
    d["source"] = "audio clock model" if model is not None else "block log times"
    w = res.warning()
    if w:
        log.warning("%s", w)
    return d
