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
from fitting.jaw_map import apply_jaw_map
from fitting.label_map import apply_label_map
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
        index = TakeIndex.read(reader, take)
        n = index.n
        prog = progress_path(take)
        loaded = None if force else LabelState.load(prog, n)
        state, start_i = loaded if loaded is not None else (LabelState.empty(n), 0)
        fitter = FrameFitter(rig, info.calibration, _fit_for_depth_rate(cfg.fit, index.depth_t))
        lm_src, lm_name = _open_landmarks(cfg)
        try:
            _TakeFits(fitter, cfg, lm_src, index, state).run(reader, start_i, prog, progress)
        finally:
            if lm_src is not None:
                lm_src.close()
        state.map_jaw(rig.jaw_map)
        state.map_labels(rig.label_map)
        av = None
        if cfg.av_check and "/audio" in topics:
            rgb_host = index.rgb_t if index.rgb_host is None else index.rgb_host
            av = _av_check(reader, info, rgb_host, state.weights,
                           av_frames(state.sources, state.trusted), cfg.av)  # fmt: skip
    depth_frames = int((index.depth_of_rgb >= 0).sum())
    meta = {
        "take": str(take.name),
        "rig": rig.name,
        "rig_provenance": rig.provenance[:4000],
        "landmark_source": lm_name,
        "software_version": software_version,
        "frames": str(n),
        "depth_frames": str(depth_frames),
        "trusted": str(int(state.trusted.sum())),
        "jaw_map": json.dumps(rig.jaw_map.tolist()),  # [] : jawOpen as fitted
        # the rig's label map (fitting.label_map) or none (labels as fitted)
        "label_map": f"the rig's, {rig.label_map.shape[0]} x {rig.label_map.shape[1]}"
        if rig.label_map.size
        else "none",
        "fit_config": json.dumps(_cfg_dict(dataclasses.replace(cfg, fit=fitter.cfg))),
        "interpolation": "RGB frames without depth: weights linear, pose slerp+lerp between "
        "the neighbouring depth fits, then a landmark fit with that prior; gaze from the frame",
    }
    if av is not None:
        meta["av_offset"] = json.dumps(av)
    state.write(out, meta, index)
    prog.unlink(missing_ok=True)
    return LabelResult(out, n, int(state.trusted.sum()), depth_frames, lm_name, av)


def _cfg_dict(cfg: LabelConfig) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


@dataclass(frozen=True)
class TakeIndex:
    """The frames of a take, read without decoding an image: each RGB frame's log time (its
    key in the take and in the labels), clock segment and sequence number (the sequence
    restarts after a camera reset), each depth frame's log time, and the depth frame paired
    with each RGB frame (-1: none). ``rgb_host`` is each RGB frame's host time through its
    segment's clock model (``SessionReader.take_frames``), the time the A/V check uses."""

    rgb_t: npt.NDArray[np.int64]
    rgb_seq: npt.NDArray[np.int64]
    depth_t: npt.NDArray[np.int64]
    depth_of_rgb: npt.NDArray[np.int64]
    rgb_segment: npt.NDArray[np.int64] | None = None
    rgb_host: npt.NDArray[np.int64] | None = None

    @property
    def n(self) -> int:
        return len(self.rgb_t)

    @classmethod
    def read(cls, reader: Any, take: Path) -> TakeIndex:
        """Raises:
        LabelError: the take has no RGB or no depth frames."""
        rgb = reader.take_frames("rgb")
        rgb_t = rgb.log_ns
        depth_t = [msg.log_time for _s, _c, msg in reader.raw_messages(["/depth"])]
        if not len(rgb_t):
            raise LabelError(f"{take} has no RGB frames", hint="Check the take with avrig inspect.")
        if not depth_t:
            raise LabelError(
                f"{take} has no depth frames", hint="Check the take with avrig inspect."
            )
        rgb_t_a = rgb_t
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
        return cls(rgb_t_a, rgb.seq, depth_t_a, depth_of_rgb, rgb.segment, rgb.t_host_ns)


@dataclass
class LabelState:
    """Every RGB frame's label so far, one row per frame (resumable: :meth:`save` and
    :meth:`load` are the progress file).

    ``landmarks_px`` are the fitted rig's landmarks, ``observed_px`` the landmark source's
    (nan: none); ``quality`` is (ICP fitness, inlier RMSE mm, landmark residual px).
    """

    weights: npt.NDArray[np.float32]  # (n, 52)
    poses: F64  # (n, 6)
    landmarks_px: F64  # (n, 68, 2)
    quality: F64  # (n, 3)
    trusted: npt.NDArray[np.bool_]
    done: npt.NDArray[np.bool_]
    sources: list[str]
    reasons: list[str]
    observed_px: F64  # (n, 68, 2)

    @classmethod
    def empty(cls, n: int) -> LabelState:
        return cls(
            weights=np.zeros((n, N_BLENDSHAPES), dtype=np.float32),
            poses=np.zeros((n, 6)),
            landmarks_px=np.full((n, 68, 2), np.nan),
            quality=np.full((n, 3), np.nan),
            trusted=np.zeros(n, dtype=bool),
            done=np.zeros(n, dtype=bool),
            sources=[""] * n,
            reasons=[""] * n,
            observed_px=np.full((n, 68, 2), np.nan),
        )

    def store(self, i: int, res: FitResult, fitter: FrameFitter) -> None:
        """Frame ``i`` labelled by the fit ``res``."""
        self.weights[i] = res.weights
        self.poses[i] = res.pose
        self.landmarks_px[i] = fitter.landmarks_px(res.weights, res.pose)
        q = res.quality
        self.quality[i] = (q.fitness, q.rmse_mm, q.landmark_px)
        self.trusted[i] = q.trusted
        self.reasons[i] = q.reason
        self.sources[i] = res.source
        self.done[i] = True

    def map_jaw(self, knots: F64) -> None:
        """The rig's jaw map (:mod:`fitting.jaw_map`) on every labelled frame, once all are
        fitted (the fits, their warm starts and the progress file stay in the rig's jawOpen;
        a flagged frame stays 0)."""
        sel = self._labelled()
        self.weights[sel] = apply_jaw_map(knots, self.weights[sel])

    def map_labels(self, label_map: F64) -> None:
        """The rig's label map (:mod:`fitting.label_map`) on every labelled frame, after the
        jaw map (a flagged frame stays 0)."""
        sel = self._labelled()
        self.weights[sel] = apply_label_map(label_map, self.weights[sel])

    def _labelled(self) -> npt.NDArray[np.bool_]:
        """The frames fitted and not flagged (a flagged frame's source is ``none``)."""
        return np.array([s != "none" for s in self.sources], dtype=bool) & self.done

    def flag(self, i: int, reason: str) -> None:
        """Frame ``i`` has no label: weights 0, pose nan, not trusted, and why."""
        self.weights[i] = 0.0
        self.poses[i] = np.nan
        self.quality[i] = np.nan
        self.trusted[i] = False
        self.reasons[i] = reason
        self.sources[i] = "none"
        self.done[i] = True

    def usable(self, i: int | None) -> bool:
        """Frame ``i`` has a trusted label (an end an RGB-only frame can lean on)."""
        return i is not None and bool(self.done[i]) and bool(self.trusted[i])

    def save(self, path: Path, next_i: int) -> None:
        """Write the progress file atomically: frames from ``next_i`` on are redone."""
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, n=np.int64(len(self.done)), next=np.int64(next_i), W=self.weights,
                 P=self.poses, LM=self.landmarks_px, Q=self.quality, trusted=self.trusted,
                 done=self.done, sources=np.str_(json.dumps(self.sources)),
                 reasons=np.str_(json.dumps(self.reasons)), obs_lm=self.observed_px)  # fmt: skip
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path, n: int) -> tuple[LabelState, int] | None:
        """The saved state and the frame to go on from, or ``None`` when there is no usable
        progress file for a take of ``n`` RGB frames."""
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                if int(z["n"]) != n:
                    return None
                state = cls(z["W"], z["P"], z["LM"], z["Q"], z["trusted"], z["done"],
                            list(json.loads(str(z["sources"]))),
                            list(json.loads(str(z["reasons"]))), z["obs_lm"])  # fmt: skip
                return state, int(z["next"])
        except (OSError, KeyError, ValueError):
            return None

    def write(self, out: Path, meta: dict[str, str], index: TakeIndex) -> None:
        """The labels file (whole or nothing: :class:`fitting.labels.LabelsWriter`)."""
        writer = LabelsWriter(out, meta)
        try:
            for i in range(len(self.done)):
                q = self.quality[i]
                writer.write(FrameLabel(
                    t_host_ns=int(index.rgb_t[i]), rgb_seq=int(index.rgb_seq[i]),
                    rgb_segment=0 if index.rgb_segment is None else int(index.rgb_segment[i]),
                    blendshapes=self.weights[i], head_pose=self.poses[i],
                    landmarks_px=self.landmarks_px[i], trusted=bool(self.trusted[i]),
                    reason=self.reasons[i], icp_fitness=float(q[0]), icp_rmse_mm=float(q[1]),
                    landmark_px=float(q[2]), source=self.sources[i],
                    depth_seq=int(index.depth_of_rgb[i]),
                ))  # fmt: skip
            writer.close()
        except BaseException:
            writer.abort()
            raise

    def landmark_bias(self, depth_of_rgb: npt.NDArray[np.int64]) -> F64:
        """Per-landmark median offset of the source from the fitted rig on trusted depth
        frames (a detector's landmarks sit a little off the rig's landmark vertices,
        consistently)."""
        sel = self.trusted & (depth_of_rgb >= 0) & np.isfinite(self.observed_px).all(axis=(1, 2))
        if sel.sum() < 3:
            return np.zeros((68, 2))
        return np.median(self.observed_px[sel] - self.landmarks_px[sel], axis=0)


class _TakeFits:
    """Fits every RGB frame of one take into a :class:`LabelState`: depth frames in order,
    each warm-started from the last trusted one, and the RGB-only frames between two depth
    frames once both are fitted."""

    def __init__(
        self, fitter: FrameFitter, cfg: LabelConfig, lm_src: Any, index: TakeIndex,
        state: LabelState,
    ) -> None:  # fmt: skip
        self.fitter = fitter
        self.cfg = cfg
        self.lm_src = lm_src
        self.index = index
        self.state = state

    def run(
        self, reader: Any, start_i: int, prog: Path, progress: Callable[[int, int], None] | None
    ) -> None:
        """Fit every RGB frame from ``start_i`` on, in chunks of ``cfg.chunk_frames``, the
        state saved to ``prog`` after each chunk."""
        from capture.messages import DepthFrame, VideoFrame

        st, ix, n = self.state, self.index, self.index.n
        rgb_t, depth_of_rgb = ix.rgb_t, ix.depth_of_rgb
        depth_idx = np.nonzero(depth_of_rgb >= 0)[0]
        # warm start: the last fitted depth frame before start_i
        before = depth_idx[depth_idx < start_i]
        have_prev = len(before) > 0 and st.usable(int(before[-1]))
        w_prev = st.weights[before[-1]].astype(np.float64) if have_prev else np.zeros(N_BLENDSHAPES)
        p_prev = st.poses[before[-1]].copy() if have_prev else None
        pending: list[tuple[int, npt.NDArray[np.uint8] | None]] = []  # RGB-only frames
        images: dict[int, npt.NDArray[np.uint8]] = {}
        depths: dict[int, npt.NDArray[np.uint16]] = {}
        t_index = {int(t): i for i, t in enumerate(rgb_t)}
        i0 = start_i
        while i0 < n:
            i1 = min(n, i0 + self.cfg.chunk_frames)
            t_lo = int(rgb_t[i0]) - 20_000_000
            t_hi = int(rgb_t[i1 - 1]) + 20_000_000
            for rec in reader.messages(["/rgb", "/depth"], start_ns=t_lo, end_ns=t_hi):
                m = rec.message
                if isinstance(m, VideoFrame):
                    i = t_index.get(rec.t_host_ns)
                    if i is not None and i0 <= i < i1:
                        images[i] = m.bgr()
                elif isinstance(m, DepthFrame):
                    # the RGB frame this depth frame was paired with, by time
                    i = int(depth_idx[int(np.argmin(np.abs(rgb_t[depth_idx] - rec.t_host_ns)))])
                    if i0 <= i < i1:
                        depths[i] = m.depth_mm
            for i in range(i0, i1):
                bgr = images.pop(i, None)
                lm = self._detect(i, bgr)
                if depth_of_rgb[i] < 0:
                    pending.append((i, bgr))
                    continue
                d = depths.pop(i, None)
                if d is None:
                    st.flag(i, "depth frame missing from the file")
                    continue
                res = self._fit_depth_frame(d, bgr, lm, w_prev, p_prev)
                st.store(i, res, self.fitter)
                st.sources[i] = f"{res.source} (d{int(depth_of_rgb[i])})"
                if res.quality.trusted:
                    w_prev, p_prev = res.weights, res.pose
                elif not res.quality.fitness >= self.fitter.cfg.gate_min_fitness:
                    p_prev = None  # lost: re-acquire from scratch
                # the RGB-only frames before this depth frame can be labelled now
                self._label_between(pending, i)
                pending = []
                if progress is not None:
                    progress(int(st.done.sum()), n)
            i0 = i1
            st.save(prog, i0 if not pending else pending[0][0])
        # frames after the last depth frame: hold the last fit
        self._label_between(pending, None)
        if progress is not None:
            progress(int(st.done.sum()), n)

    def _detect(self, i: int, bgr: npt.NDArray[np.uint8] | None) -> F64 | None:
        if self.lm_src is None or bgr is None:
            return None
        det = self.lm_src.detect(bgr, int(self.index.rgb_t[i] // 1_000_000))
        if det is None:
            return None
        lm = np.asarray(det.points_px, dtype=np.float64)
        self.state.observed_px[i] = lm
        return lm

    def _fit_depth_frame(
        self,
        depth: npt.NDArray[np.uint16],
        bgr: npt.NDArray[np.uint8] | None,
        lm: F64 | None,
        w_prev: F64,
        p_prev: F64 | None,
    ) -> FitResult:
        fitter = self.fitter
        if p_prev is None:
            guess = _pnp_pose(fitter, lm) if lm is not None else None
            if guess is None:
                guess = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 600.0])
            p_prev = fitter.coarse_pose(depth, guess, np.zeros(N_BLENDSHAPES))
            w_prev = np.zeros(N_BLENDSHAPES)
        return fitter.fit(w_prev, p_prev, depth_mm=depth, landmarks_px=lm, bgr=bgr)

    def _label_between(
        self, pending: list[tuple[int, npt.NDArray[np.uint8] | None]], right: int | None
    ) -> None:
        """RGB frames between two depth fits: interpolation, then landmarks and gaze."""
        if not pending:
            return
        st, fitter = self.state, self.fitter
        rgb_t, depth_of_rgb = self.index.rgb_t, self.index.depth_of_rgb
        left_candidates = [j for j in range(pending[0][0] - 1, -1, -1) if depth_of_rgb[j] >= 0]
        left = left_candidates[0] if left_candidates else None
        bias = st.landmark_bias(depth_of_rgb)
        for i, bgr in pending:
            ends = [e for e in (left, right) if e is not None and st.usable(e)]
            if not ends:
                st.flag(i, "no trusted depth fit on either side")
                continue
            if len(ends) == 2:
                a, b = ends
                f = float((rgb_t[i] - rgb_t[a]) / max(rgb_t[b] - rgb_t[a], 1))
                w = (1 - f) * st.weights[a].astype(np.float64) + f * st.weights[b].astype(
                    np.float64
                )
                pose = _interp_pose(st.poses[a], st.poses[b], f)
                src = f"interp(d{depth_of_rgb[a]},d{depth_of_rgb[b]})"
                w = self._seal_between(bgr, w, pose, st.weights[a], st.weights[b])
            else:
                a = ends[0]
                w, pose = st.weights[a].astype(np.float64), st.poses[a].copy()
                src = f"hold(d{depth_of_rgb[a]})"
            lm = st.observed_px[i] if np.isfinite(st.observed_px[i]).all() else None
            if lm is not None:
                lm_c = lm - np.nan_to_num(bias)
                res = fitter.fit(w, pose, landmarks_px=lm_c, prior=w,
                                 prior_weight=self.cfg.interp_prior_weight, bgr=bgr)  # fmt: skip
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
            st.store(i, res, fitter)

    def _seal_between(
        self, bgr: npt.NDArray[np.uint8] | None, w: F64, pose: F64, wa: F64, wb: F64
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
        return sealed if self.fitter.lips_sealed_in_image(bgr, w, sealed, pose) else w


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


def av_frames(sources: list[str], trusted: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """The frames the A/V check reads: trusted, with a depth fit of their own. A frame
    interpolated between two depth fits places a lip release where the interpolation (and
    the image's sealed-or-not) puts it, not where it was seen: read as well, on 60 fps takes
    of held-out subject 5 they moved readings within 5 ms (refused, or -5.0 ms) to -7.2 and
    -20.2 ms marked reliable (docs/labeller.md, "25 Dec, session 9: seen past the lips")."""
    own = np.array([s.startswith("depth") for s in sources], dtype=bool)
    return np.asarray(trusted, dtype=bool) & own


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
