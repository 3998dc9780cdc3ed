"""The ARKit-52 face rig: a head mesh, 52 linear blendshapes, iBUG-68 landmarks, paint.

The generic rig (``generic_rig()``) is a procedural head of our own making (see
``fitting.rig_mesh`` for the mesh and ``fitting.rig_shapes`` for the shapes); the labeller fits
it, and the simulator renders personalised copies of it (``sim.subject``).

Head frame, in mm: origin at the head's centre (between the ears); axes like the camera's when
the head looks straight into it: x right (image right = the subject's LEFT), y down, z forward
away from the camera, so the face points to -z. "Left" in an ARKit name is the subject's left:
+x here.

Paint is procedural and evaluated at points in NEUTRAL coordinates (a renderer interpolates
``neutral_mm`` at its ray hits), so features stay sharp at any resolution and follow the mesh
as it deforms. Only what slides over the skin depends on the weights: the iris and pupil
(gaze) and the visible eye opening (blink, squint, wide). A personalised rig keeps painting
in the generic (canonical) coordinates: its neutral is the generic one moved by a smooth
warp (``warp_*``), which paint inverts.
"""

from __future__ import annotations

import enum
import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capture.errors import ConfigError
from fitting.arkit import INDEX, N_BLENDSHAPES
from fitting.jaw_map import check_knots
from fitting.label_map import check_label_map
from fitting.rig_mesh import (
    BROW_INNER_X_MM,
    BROW_OUTER_X_MM,
    EYE_HALF_WIDTH_MM,
    EYE_X_MM,
    EYE_Y_MM,
    GAZE_X_MM,
    GAZE_Y_MM,
    IRIS_RADIUS_MM,
    POCKET_LOWER_LIP,
    POCKET_LOWER_TEETH,
    POCKET_PROFILE_MM,
    POCKET_TONGUE,
    POCKET_UPPER_LIP,
    POCKET_UPPER_TEETH,
    PUPIL_RADIUS_MM,
    MeshBuild,
    brow_curve,
    build_mesh,
    eye_lid_curves,
    lip_heights,
    smoothstep,
)
from fitting.rig_shapes import build_deltas, mouth_close_from_jaw

N_LANDMARKS = 68
_FILE_VERSION = 1


class Region(enum.IntEnum):
    """Painted regions (albedo classes for the renderer, and meanings for tests)."""

    SKIN = 0
    LIPS = 1
    SCLERA = 2
    IRIS = 3
    PUPIL = 4
    BROW = 5
    MOUTH_INTERIOR = 6
    TEETH = 7
    TONGUE = 8
    NOSTRIL = 9
    EYELID_LINE = 10


@dataclass(frozen=True, eq=False)
class FaceRig:
    """A head mesh with 52 linear ARKit blendshapes, landmarks and procedural paint.

    Attributes:
        neutral_mm: (V,3) float64 neutral vertices, head frame, mm.
        faces: (F,3) int32 triangles, counter-clockwise seen from outside (normals point
            out of the skin; in the mouth pocket they point into the cavity).
        deltas_mm: (52,V,3) float32 displacement per blendshape at weight 1, ARKit order.
        landmark_vertices: (68,) int vertex ids in the iBUG-68 layout (points 36-41 are the
            eye on the IMAGE left, i.e. the subject's right eye, at -x).
        name: the rig's name ("generic" or the subject's).
        provenance: JSON text: how the rig was made (generator, seed, parameters), kept for
            personalization.
        seam_mm: (M,3) the lip seam in canonical coordinates, by x (paint's mouth model).
        nostril_mm: (2,3) nostril centres in canonical coordinates (right, left).
        warp_centres_mm, warp_sigmas_mm, warp_vectors_mm: a gaussian RBF field W with
            neutral = canonical + W(canonical); empty for the generic rig.
        jaw_map: (K,2) knots, rig jawOpen -> label jawOpen, that the labeller's output goes
            through (:mod:`fitting.jaw_map`, personalization step 5); empty (the generic
            rig, a rig file written before the map) is the identity.
        label_map: (52,53) the labeller's readings -> labels, a linear map per control learnt
            from the enrollment's holds (:mod:`fitting.label_map`, personalization step 6),
            applied after the jaw map; empty (0,53) is the identity.
    """

    neutral_mm: np.ndarray
    faces: np.ndarray
    deltas_mm: np.ndarray
    landmark_vertices: np.ndarray
    name: str = "generic"
    provenance: str = "{}"
    seam_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    nostril_mm: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    warp_centres_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    warp_sigmas_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    warp_vectors_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    jaw_map: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    label_map: np.ndarray = field(default_factory=lambda: np.zeros((0, 53)))

    def __post_init__(self) -> None:
        object.__setattr__(self, "jaw_map", check_knots(self.jaw_map))
        object.__setattr__(self, "label_map", check_label_map(self.label_map))
        v = self.neutral_mm
        if v.ndim != 2 or v.shape[1] != 3:
            raise ConfigError(
                f"neutral_mm must be (V, 3), got {v.shape}", hint="Build rigs with generic_rig()."
            )
        if self.deltas_mm.shape != (N_BLENDSHAPES, v.shape[0], 3):
            raise ConfigError(
                f"deltas_mm must be (52, {v.shape[0]}, 3), got {self.deltas_mm.shape}",
                hint="One displacement field per ARKit blendshape, in fitting.arkit order.",
            )
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or self.faces.max() >= v.shape[0]:
            raise ConfigError(
                "faces must be (F, 3) vertex ids", hint="Build rigs with generic_rig()."
            )
        if self.landmark_vertices.shape != (N_LANDMARKS,):
            raise ConfigError(
                "landmark_vertices must be 68 ids (iBUG layout)",
                hint="Build rigs with generic_rig().",
            )

    # ---- geometry ----------------------------------------------------------------------
    def shape(self, weights: np.ndarray) -> np.ndarray:
        """Vertices (V,3) mm for 52 weights: neutral + sum_i w_i delta_i (linear, like ARKit).

        Weights are used as given (the solver may probe outside [0, 1]).

        Raises:
            ConfigError: weights are not 52 numbers.
        """
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.size != N_BLENDSHAPES:
            raise ConfigError(
                f"expected 52 blendshape weights, got {w.size}", hint="Use fitting.arkit order."
            )
        if not w.any():
            return self.neutral_mm.copy()
        # One float32 matrix-vector product over the (52, 3V) view of the deltas (a view when
        # they are C-contiguous, as built): 20x faster than a tensordot over fancy-indexed
        # rows, and zero weights add exact zeros.
        flat = self.deltas_mm.reshape(N_BLENDSHAPES, -1)
        d = (w.astype(np.float32) @ flat).reshape(-1, 3)
        return self.neutral_mm + d

    def landmarks(self, vertices: np.ndarray) -> np.ndarray:
        """(68,3) iBUG-68 landmark positions of a vertex array (from ``shape``)."""
        return np.asarray(vertices)[self.landmark_vertices]

    def vertex_normals(self, vertices: np.ndarray | None = None) -> np.ndarray:
        """Area-weighted unit vertex normals (outward) of ``vertices`` (default neutral)."""
        return _normals(self.neutral_mm if vertices is None else vertices, self.faces)

    # ---- paint -------------------------------------------------------------------------
    def canonical(self, points_neutral_mm: np.ndarray) -> np.ndarray:
        """Invert the personalization warp: canonical points for points in neutral coordinates.

        Inside the face's box the inverse comes from a 4 mm grid (trilinear, error well under
        0.1 mm for the warps of sim.subject); elsewhere from the fixed point q = p - W(q).
        """
        p = np.asarray(points_neutral_mm, dtype=np.float64)
        if self.warp_centres_mm.shape[0] == 0:
            return p
        from scipy.ndimage import map_coordinates

        lo, step, grid = self._inverse_grid
        f = (p - lo) / step
        inside = np.all((f >= 0.0) & (f <= np.array(grid.shape[1:]) - 1.0), axis=1)
        q = p.copy()
        if np.any(inside):
            c = f[inside].T
            for k in range(3):
                q[inside, k] -= map_coordinates(grid[k], c, order=1, mode="nearest")
        if not np.all(inside):
            q[~inside] = self._invert_exact(p[~inside])
        return q

    def canonical_exact(self, points_neutral_mm: np.ndarray) -> np.ndarray:
        """:meth:`canonical` by the fixed point alone (no grid): for a few thousand points
        (the labeller's vertices), cheaper than building the grid (about a second)."""
        p = np.asarray(points_neutral_mm, dtype=np.float64)
        return p if self.warp_centres_mm.shape[0] == 0 else self._invert_exact(p)

    def _invert_exact(self, p: np.ndarray) -> np.ndarray:
        q = p.copy()
        for _ in range(3):  # fixed point q = p - W(q); |grad W| < 0.3 by construction
            q = p - _rbf(q, self.warp_centres_mm, self.warp_sigmas_mm, self.warp_vectors_mm)
        return q

    @functools.cached_property
    def _inverse_grid(self) -> tuple[np.ndarray, float, np.ndarray]:
        lo = np.array([-96.0, -150.0, -150.0])
        step = 4.0
        axes = [np.arange(lo[k], hi + 1e-9, step) for k, hi in enumerate((96.0, 134.0, -22.0))]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        disp = (g - self._invert_exact(g)).T.reshape(3, *(a.size for a in axes))
        return lo, step, disp

    def paint(self, points_neutral_mm: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Region label (uint8) of surface points given in neutral coordinates, at ``weights``.

        Eyes: sclera, iris and pupil inside the opening; the iris follows eyeLook*, the opening
        closes from the top with eyeBlink (none left at 1), narrows with eyeSquint, grows with
        eyeWide, and a dark lid line rides its upper edge. Brows, lips and nostrils are fixed
        on the skin (they move because the skin does). Points behind the lip seam are the
        mouth pocket: inner lips, teeth, tongue and the dark cavity.

        Raises:
            ConfigError: points are not (N, 3) or weights not 52 numbers.
        """
        p = np.asarray(points_neutral_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ConfigError(
                f"points must be (N, 3), got {p.shape}", hint="Pass neutral-frame hit points."
            )
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.size != N_BLENDSHAPES:
            raise ConfigError(
                f"expected 52 blendshape weights, got {w.size}", hint="Use fitting.arkit order."
            )
        out = np.zeros(p.shape[0], dtype=np.uint8)
        # Only the face is painted: skip the back of the head before inverting the warp
        # (which moves points by well under 15 mm).
        idx = np.nonzero(p[:, 2] < -35.0)[0]
        out[idx] = self.paint_canonical(self.canonical(p[idx]), w)
        return out

    def paint_canonical(self, canonical_mm: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """:meth:`paint` of points already in canonical coordinates (``canonical`` of
        neutral points): the labeller carries each vertex's canonical point and mixes them
        barycentrically, which spares it the inverse warp per hit."""
        q = np.asarray(canonical_mm, dtype=np.float64)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        out = np.zeros(q.shape[0], dtype=np.uint8)
        idx = np.arange(q.shape[0])
        keep = q[:, 2] < -50.0
        idx, q = idx[keep], q[keep]
        if idx.size == 0:
            return out
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        ax = np.abs(x)
        lab = np.zeros(idx.size, dtype=np.uint8)

        def region(box: np.ndarray, painter, *args) -> None:
            # Each feature is evaluated only inside its bounding box: paint runs per frame.
            sel = np.nonzero(box)[0]
            if sel.size:
                sub = lab[sel]
                painter(sub, x[sel], y[sel], z[sel], *args)
                lab[sel] = sub

        region((np.abs(ax - 33.0) < 23.0) & (y > -52.0) & (y < -24.0), _paint_brows)
        region((ax < 32.0) & (y > 28.0) & (y < 75.0), _paint_lips, self.seam_mm)
        region((ax < 16.0) & (y > 16.0) & (y < 42.0), _paint_nostrils, self.nostril_mm)
        for sgn, side in ((1.0, "Left"), (-1.0, "Right")):
            eye_box = (np.abs(x - sgn * EYE_X_MM) < 18.0) & (y > -34.0) & (y < -6.0)
            region(eye_box, _paint_eye, sgn, side, w)
        region((ax < 32.0) & (y > 25.0) & (y < 80.0), _paint_pocket, self.seam_mm)
        out[idx] = lab
        return out

    # ---- files -------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write the rig to an .npz (plain arrays, no pickle)."""
        np.savez_compressed(
            Path(path),
            version=np.int64(_FILE_VERSION),
            neutral_mm=self.neutral_mm,
            faces=self.faces,
            deltas_mm=self.deltas_mm,
            landmark_vertices=self.landmark_vertices,
            name=np.str_(self.name),
            provenance=np.str_(self.provenance),
            seam_mm=self.seam_mm,
            nostril_mm=self.nostril_mm,
            warp_centres_mm=self.warp_centres_mm,
            warp_sigmas_mm=self.warp_sigmas_mm,
            warp_vectors_mm=self.warp_vectors_mm,
            jaw_map=self.jaw_map,
            label_map=self.label_map,
        )

    @classmethod
    def load(cls, path: str | Path) -> FaceRig:
        """Read a rig written by ``save``.

        Raises:
            ConfigError: the file is not a rig file of a version this code reads.
        """
        try:
            with np.load(Path(path), allow_pickle=False) as f:
                if int(f["version"]) != _FILE_VERSION:
                    raise ConfigError(
                        f"{path}: rig file version {int(f['version'])}, this code reads {_FILE_VERSION}",
                        hint="Re-save the rig with this version of avrig.",
                    )
                return cls(
                    neutral_mm=f["neutral_mm"].astype(np.float64),
                    faces=f["faces"].astype(np.int32),
                    deltas_mm=f["deltas_mm"].astype(np.float32),
                    landmark_vertices=f["landmark_vertices"].astype(np.int64),
                    name=str(f["name"]),
                    provenance=str(f["provenance"]),
                    seam_mm=f["seam_mm"],
                    nostril_mm=f["nostril_mm"],
                    warp_centres_mm=f["warp_centres_mm"],
                    warp_sigmas_mm=f["warp_sigmas_mm"],
                    warp_vectors_mm=f["warp_vectors_mm"],
                    # optional: rigs written before the jaw map label the jaw as fitted
                    jaw_map=f["jaw_map"] if "jaw_map" in f.files else np.zeros((0, 2)),
                    label_map=f["label_map"] if "label_map" in f.files else np.zeros((0, 53)),
                )
        except KeyError as e:
            raise ConfigError(
                f"{path} is not an avrig rig file (missing {e})",
                hint="Write rigs with FaceRig.save.",
            ) from None

    @property
    def provenance_dict(self) -> dict:
        return json.loads(self.provenance)


def _rbf(q: np.ndarray, centres: np.ndarray, sigmas: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    # |q - c|^2 through one matrix product: paint runs this on every hit of every frame.
    inv = -0.5 / sigmas**2
    d2 = (
        (q * q).sum(axis=1)[:, None]
        - 2.0 * (q @ centres.T)
        + (centres * centres).sum(axis=1)[None, :]
    )
    return np.exp(np.maximum(d2, 0.0) * inv[None, :]) @ vectors


def warp_field(
    q: np.ndarray, centres: np.ndarray, sigmas: np.ndarray, vectors: np.ndarray
) -> np.ndarray:
    """The personalization warp W(q) (gaussian RBF) at canonical points ``q`` (N,3) mm."""
    return _rbf(np.asarray(q, dtype=np.float64), centres, sigmas, vectors)


def _interp_seam(seam: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    half = 0.5 * (abs(seam[0, 0]) + abs(seam[-1, 0]))
    return np.interp(x, seam[:, 0], seam[:, 1]), np.interp(x, seam[:, 0], seam[:, 2]), half


def _paint_brows(lab: np.ndarray, x, y, z) -> None:
    """A band along brow_curve with rounded ends."""
    ax = np.abs(x)
    yc, th = brow_curve(ax)
    mid = 0.5 * (BROW_INNER_X_MM + BROW_OUTER_X_MM)
    half_len = 0.5 * (BROW_OUTER_X_MM - BROW_INNER_X_MM)
    ends = np.sqrt(np.clip(1.0 - ((ax - mid) / half_len) ** 6, 0.0, 1.0))
    lab[(np.abs(y - yc) < 0.5 * th * ends) & (z < -70.0)] = Region.BROW


def _paint_lips(lab: np.ndarray, x, y, z, seam: np.ndarray) -> None:
    """Red lip heights above and below the seam (the pocket is painted over it later)."""
    sy, _, half = _interp_seam(seam, x)
    hu, hl = lip_heights(x, half)
    lab[(np.abs(x) < half) & (y > sy - hu) & (y < sy + hl)] = Region.LIPS


def _paint_nostrils(lab: np.ndarray, x, y, z, nostrils: np.ndarray) -> None:
    for c in nostrils:
        r = ((x - c[0]) / 3.4) ** 2 + ((y - c[1]) / 2.6) ** 2 + ((z - c[2]) / 4.6) ** 2
        lab[r < 1.0] = Region.NOSTRIL


def _paint_eye(lab: np.ndarray, x, y, z, sgn: float, side: str, w: np.ndarray) -> None:
    blink = w[INDEX["eyeBlink" + side]]
    squint = w[INDEX["eyeSquint" + side]]
    wide = w[INDEX["eyeWide" + side]]
    down, up = w[INDEX["eyeLookDown" + side]], w[INDEX["eyeLookUp" + side]]
    look_in, look_out = w[INDEX["eyeLookIn" + side]], w[INDEX["eyeLookOut" + side]]
    ex = sgn * EYE_X_MM
    u, top, bot = eye_lid_curves(x, ex)
    near = np.abs(u) < 1.1
    if not np.any(near):
        return
    # The lids' skin covers the eye geometrically; paint only hides what the lids cover, so
    # the opening never grows here (eyeWide shows more eye by lifting the lid's skin).
    # Paint hides a little less than the lids travel (squint, look-down), so a lid that a
    # subject moves less than the generic one still shows eye, not skin, under its edge.
    close = float(np.clip(blink + 0.1 * down - 0.1 * up + 0.1 * squint - 0.1 * wide, 0.0, 1.0))
    # eyeBlink brings the lid's edge to 0.8 mm above the lower lid, which rises to meet it at
    # the end: follow that edge, so paint and geometry agree half way too.
    opening = bot - top
    top_w = top + close * (opening - 0.8) + 0.8 * float(smoothstep(0.85, 1.0, np.array(close)))
    bot_w = bot - (bot - top) * 0.15 * squint
    inside = (np.abs(u) < 1.0) & (y > top_w) & (y < bot_w)
    ix = ex + sgn * (look_out - look_in) * GAZE_X_MM
    iy = EYE_Y_MM + (down - up) * GAZE_Y_MM
    r = np.hypot(x - ix, y - iy)
    lab[inside] = Region.SCLERA
    lab[inside & (r < IRIS_RADIUS_MM)] = Region.IRIS
    lab[inside & (r < PUPIL_RADIUS_MM)] = Region.PUPIL
    # The lash line is painted on the upper lid's margin band (on the skin, so it rides down
    # with the lid when the eye closes).
    u_out = np.clip(u * sgn, -1.0, 1.0)
    line_mm = 1.2 + 0.7 * np.clip(u_out, 0.0, 1.0)  # lashes thicken toward the outer corner
    lid_line = (np.abs(u) < 1.06) & (y <= top) & (y > top - line_mm) & ~inside
    lab[lid_line & (lab == Region.SKIN)] = Region.EYELID_LINE


def _paint_pocket(lab: np.ndarray, x, y, z, seam: np.ndarray) -> None:
    sy, sz, half = _interp_seam(seam, x)
    cand = (np.abs(x) < half) & (z > sz + 0.05) & (np.abs(y - sy) < 20.0) & (z < sz + 45.0)
    if not np.any(cand):
        return
    ci = np.nonzero(cand)[0]
    scale = np.sqrt(np.clip(1.0 - (x[ci] / half) ** 2, 0.0025, 1.0))
    pts = np.stack([(y[ci] - sy[ci]) / scale, (z[ci] - sz[ci]) / scale], axis=1)
    a = POCKET_PROFILE_MM[:-1]
    b = POCKET_PROFILE_MM[1:]
    ab = b - a
    t = np.clip(
        ((pts[:, None, :] - a[None]) * ab[None]).sum(-1) / (ab * ab).sum(-1)[None], 0.0, 1.0
    )
    closest = a[None] + t[..., None] * ab[None]
    d2 = ((pts[:, None, :] - closest) ** 2).sum(-1)
    seg = np.argmin(d2, axis=1)
    rows = np.arange(ci.size)
    # On the pocket only: the skin below the lower lip also lies behind the seam's depth.
    on = np.sqrt(d2[rows, seg]) * scale < 1.2
    ci, seg, rows = ci[on], seg[on], rows[on]
    pos = seg + t[rows, seg]  # control-point position along the loop
    reg = np.full(ci.size, Region.MOUTH_INTERIOR, dtype=np.uint8)
    for (lo, hi), r in (
        (POCKET_UPPER_LIP, Region.LIPS),
        (POCKET_UPPER_TEETH, Region.TEETH),
        (POCKET_TONGUE, Region.TONGUE),
        (POCKET_LOWER_TEETH, Region.TEETH),
        (POCKET_LOWER_LIP, Region.LIPS),
    ):
        reg[(pos >= lo) & (pos <= hi)] = r
    lab[ci] = reg


def _nostril_centres(b: MeshBuild) -> np.ndarray:
    """Centres of the nostrils: the middle of the nose's underside at x = +-7.5 mm."""
    v = b.vertices
    normals = _normals(v, b.faces)
    out = []
    for sx in (-7.5, 7.5):
        sel = (
            (np.abs(v[:, 0] - sx) < 2.5)
            & (v[:, 1] > 18.0)
            & (v[:, 1] < 38.0)
            & (v[:, 2] < -98.0)
            & (normals[:, 1] > 0.6)
        )
        c = v[sel].mean(axis=0)
        out.append(c)
    return np.array(out)


def _normals(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = v[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, faces[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def _mirror_vertex(v: np.ndarray, b: MeshBuild, i: int) -> int:
    """The vertex at the mirror image of vertex ``i`` through x = 0 (same side of the seam)."""
    target = v[i] * np.array([-1.0, 1.0, 1.0])
    same = (b.is_pocket == b.is_pocket[i]) & (np.abs(b.upper - b.upper[i]) < 1e-9)
    cand = np.nonzero(same)[0]
    return int(cand[np.argmin(np.linalg.norm(v[cand] - target, axis=1))])


def _choose_landmarks(b: MeshBuild) -> np.ndarray:
    """iBUG-68 vertex ids on the generic mesh (see docs/rig.md for the layout)."""
    v = b.vertices
    n = _normals(v, b.faces)
    skin = ~b.is_pocket
    lower_copies = set(b.seam_lower.tolist()) - set(b.seam_upper.tolist())
    ids = np.zeros(N_LANDMARKS, dtype=np.int64)
    front = skin & (v[:, 2] < -40.0) & (n[:, 2] < -0.2)

    def nearest_xy(x: float, y: float, mask: np.ndarray) -> int:
        cand = np.nonzero(mask)[0]
        d = (v[cand, 0] - x) ** 2 + (v[cand, 1] - y) ** 2
        return int(cand[np.argmin(d)])

    # Jaw line 0-16: the face outline seen from the front, image left (-x) to image right.
    # The outline seen from the front: per direction from (0, 10) in the image plane, the
    # outermost skin vertex turned at least half away from the camera, in front of the ears;
    # then 17 points at equal arc length from 16 degrees above the horizontal on the image
    # left (about the outer eye corners' height, where iBUG's point 0 sits) round the chin.
    sil = skin & (n[:, 2] > -0.5) & (v[:, 2] < -8.0) & (v[:, 1] > -30.0) & (v[:, 1] < 110.0)
    sil_ids = np.nonzero(sil)[0]
    cx, cy = 0.0, 10.0
    ang = np.arctan2(v[sil_ids, 1] - cy, v[sil_ids, 0] - cx)
    rad = np.hypot(v[sil_ids, 0] - cx, v[sil_ids, 1] - cy)
    start = np.pi + np.radians(16.0)
    outline = []
    for a in np.linspace(start, -np.radians(16.0), 401):
        win = np.abs(np.angle(np.exp(1j * (ang - a)))) < np.radians(2.0)
        outline.append(int(sil_ids[win][np.argmax(rad[win])]))
    half = np.array(outline[:201])  # image left to the midline; the right half mirrors it
    pts = v[half, :2]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    for k in range(8):
        ids[k] = int(half[np.argmin(np.abs(arc - arc[-1] * k / 8.0))])
    mid = np.nonzero(sil & (np.abs(v[:, 0]) < 0.5))[0]
    ids[8] = int(mid[np.argmax(v[mid, 1])])  # the menton, on the midline
    mirror = {i: _mirror_vertex(v, b, i) for i in ids[:8]}
    for k in range(9, 17):
        ids[k] = mirror[ids[16 - k]]
    # Brows 17-21 (subject's right, outer to inner), 22-26 (left, inner to outer).
    for k, bx in enumerate((-52.0, -43.0, -33.0, -23.0, -14.0, 14.0, 23.0, 33.0, 43.0, 52.0)):
        yc, th = brow_curve(np.array([abs(bx)]))
        ids[17 + k] = nearest_xy(bx, float(yc[0] - 0.25 * th[0]), front)
    # Nose bridge 27-30 and tip: the most forward vertex near the midline.
    for k, ny in enumerate((-20.0, -7.0, 7.0)):
        ids[27 + k] = nearest_xy(0.0, ny, front)
    mid = np.nonzero(skin & (np.abs(v[:, 0]) < 1.5))[0]
    ids[30] = int(mid[np.argmin(v[mid, 2])])
    nose_base = skin & (v[:, 2] < -95.0)
    for k, (nx, ny) in enumerate(
        ((-13.0, 30.0), (-7.0, 32.5), (0.0, 33.5), (7.0, 32.5), (13.0, 30.0))
    ):
        ids[31 + k] = nearest_xy(nx, ny, nose_base)
    # Eyes: 36-41 subject's right eye (-x), 42-47 left eye (+x); corners, upper lid, lower lid.
    for base, ex in ((36, -EYE_X_MM), (42, EYE_X_MM)):
        # The same order in x for both eyes: corner, upper lid, upper lid, corner, lower, lower.
        for k, uu in enumerate((-1.0, -1 / 3, 1 / 3, 1.0, 1 / 3, -1 / 3)):
            x = ex + uu * EYE_HALF_WIDTH_MM
            _, top, bot = eye_lid_curves(np.array([x]), ex)
            if k in (0, 3):
                ids[base + k] = nearest_xy(x, float(top[0]), front)
            elif k in (1, 2):  # on the lid margin (rows are snapped to it), lid side
                ids[base + k] = nearest_xy(x, float(top[0]), front & (v[:, 1] <= top[0]))
            else:
                ids[base + k] = nearest_xy(x, float(bot[0]), front & (v[:, 1] >= bot[0]))
    # Lips: outer contour 48-59 and inner contour 60-67 (the seam's two copies).
    seam_x = v[b.seam_upper, 0]
    half = 0.5 * (abs(seam_x[0]) + abs(seam_x[-1]))
    seam_y = v[b.seam_upper, 1]
    hu, hl = lip_heights(np.array([-15.0, -6.0, 0.0, 6.0, 15.0]), half)
    outer_corner = skin & (~np.isin(np.arange(v.shape[0]), list(lower_copies)))
    ids[48] = nearest_xy(seam_x[0] - 1.5, seam_y[0], outer_corner)
    ids[54] = nearest_xy(seam_x[-1] + 1.5, seam_y[-1], outer_corner)
    upper_skin = front & (b.upper > 0.5)
    lower_skin = front & (b.upper < 0.5)
    sy_mid = float(np.interp(0.0, seam_x, seam_y))
    for k, lx in enumerate((-15.0, -6.0, 0.0, 6.0, 15.0)):
        ids[49 + k] = nearest_xy(lx, sy_mid - float(hu[k]) + 0.5, upper_skin)
    for k, lx in enumerate((15.0, 6.0, 0.0, -6.0, -15.0)):
        ids[55 + k] = nearest_xy(lx, sy_mid + float(hl[4 - k]) - 0.5, lower_skin)
    ids[60] = int(b.seam_upper[0])
    ids[64] = int(b.seam_upper[-1])

    def seam_at(x: float, copies: np.ndarray) -> int:
        return int(copies[np.argmin(np.abs(seam_x - x))])

    for k, lx in enumerate((-8.0, 0.0, 8.0)):
        ids[61 + k] = seam_at(lx, b.seam_upper)
    for k, lx in enumerate((8.0, 0.0, -8.0)):
        ids[65 + k] = seam_at(lx, b.seam_lower)
    return ids


@functools.lru_cache(maxsize=1)
def _generic_parts() -> tuple[MeshBuild, np.ndarray, np.ndarray, np.ndarray]:
    b = build_mesh()
    deltas = build_deltas(b)
    return b, deltas, _choose_landmarks(b), _nostril_centres(b)


def generic_mesh_build() -> MeshBuild:
    """The generic mesh with its per-vertex tables (cached), for personalization code."""
    return _generic_parts()[0]


def close_lips_delta(jaw_open_mm: np.ndarray) -> np.ndarray:
    """mouthClose matching a (personalised) jawOpen field on the generic topology."""
    return mouth_close_from_jaw(
        _generic_parts()[0], np.asarray(jaw_open_mm, dtype=np.float64)
    ).astype(np.float32)


@functools.lru_cache(maxsize=1)
def generic_rig() -> FaceRig:
    """The generic ARKit-52 rig: built once per process (about a second), deterministic."""
    b, deltas, lm, nostrils = _generic_parts()
    prov = {"generator": "fitting.rig.generic_rig", "version": _FILE_VERSION, "kind": "generic"}
    for a in (b.vertices, b.faces, deltas, lm, b.seam_mm, nostrils):
        a.setflags(write=False)  # one cached rig per process, shared by every caller
    return FaceRig(
        neutral_mm=b.vertices,
        faces=b.faces,
        deltas_mm=deltas,
        landmark_vertices=lm,
        name="generic",
        provenance=json.dumps(prov),
        seam_mm=b.seam_mm,
        nostril_mm=nostrils,
    )
