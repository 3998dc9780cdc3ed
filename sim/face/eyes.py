"""Geometric eyes: an eyeball (sclera, iris, pupil, a bulging cornea) that turns with gaze,
and two lid shells, concentric with the eyeball, whose margins follow gaze, blink, squint
and wide.

Eye frame: the eyeball's centre, axes like the head frame (x right, y down, z away from the
camera), so the resting gaze is -z. A lid shell is a band of a sphere a little larger than
the eyeball, between its margin and a hidden edge under the brow (upper) or the cheek
(lower): a point of it is at across-angle ``psi`` (about the vertical axis) and elevation
``phi`` (up positive), ``r (sin psi cos phi, -sin phi, -cos psi cos phi)``. The margin's
elevation is a function of ``psi`` and the weights; the lids meet at the canthi (corners)
and close when the upper margin passes below the lower one (the upper shell is the larger,
so it is in front there: a closed eye never shows a seam of eyeball).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fitting.arkit import INDEX
from sim.face.regions import Region

F64 = npt.NDArray[np.float64]

EYE_RADIUS_MM = 12.0
CORNEA_BULGE_MM = 0.8  # the cornea's dome above the globe, at the apex
IRIS_HALF_ANGLE = math.radians(29.0)  # about 5.8 mm iris radius on a 12 mm globe
PUPIL_HALF_ANGLE = math.radians(10.5)
UPPER_LID_RADIUS_MM = 13.4  # > eyeball + cornea, so a closed lid covers the cornea
LOWER_LID_RADIUS_MM = 13.15
LID_PSI_MAX = math.radians(86.0)  # the shells wrap this far round the globe
LID_HIDDEN_PHI = math.radians(82.0)  # the shells' hidden edges, under brow and cheek
CANTHUS_PSI = math.radians(74.0)  # where the margins meet (the eye's corners)

# Gaze ranges (degrees at weight 1), about what ARKit's eyeLook* span.
GAZE_OUT_DEG = 30.0
GAZE_IN_DEG = 30.0
GAZE_UP_DEG = 22.0
GAZE_DOWN_DEG = 26.0

N_LID_ACROSS = 27
N_LID_ROWS = 8


@dataclass(frozen=True)
class EyeballMesh:
    """One eyeball in its own frame at rest gaze: vertices, triangles, materials, and a
    per-vertex iris/limbus shade factor (albedo multiplier)."""

    vertices: F64
    faces: npt.NDArray[np.int64]
    regions: npt.NDArray[np.uint8]
    shade: F64


def eyeball_mesh(n_around: int = 28) -> EyeballMesh:
    """Rings of constant angle ``beta`` from the gaze axis; the pupil and iris edges are
    doubled rings (one per material), so their edges stay sharp at any resolution."""
    pupil = np.linspace(0.0, PUPIL_HALF_ANGLE, 3)
    iris = np.linspace(PUPIL_HALF_ANGLE, IRIS_HALF_ANGLE, 5)
    sclera = np.linspace(IRIS_HALF_ANGLE, math.radians(115.0), 9)
    gamma = np.linspace(0.0, 2.0 * math.pi, n_around, endpoint=False)
    verts, faces, regions, shade = [], [], [], []
    base = 0
    for betas, region in ((pupil, Region.PUPIL), (iris, Region.IRIS), (sclera, Region.SCLERA)):
        b, g = np.meshgrid(betas, gamma, indexing="ij")
        r = (
            EYE_RADIUS_MM
            + CORNEA_BULGE_MM * np.clip(1.0 - (b / (IRIS_HALF_ANGLE * 1.12)) ** 2, 0.0, None) ** 2
        )
        p = np.stack(
            [r * np.sin(b) * np.cos(g), r * np.sin(b) * np.sin(g), -r * np.cos(b)], axis=-1
        )
        verts.append(p.reshape(-1, 3))
        regions.append(np.full(p.shape[0] * p.shape[1], region, np.uint8))
        if region == Region.IRIS:
            # a darker limbal ring at the iris edge, a lighter collarette near the pupil
            t = (b - PUPIL_HALF_ANGLE) / (IRIS_HALF_ANGLE - PUPIL_HALF_ANGLE)
            s = 1.15 - 0.55 * t**3 + 0.06 * np.cos(9.0 * g)
        elif region == Region.SCLERA:
            s = 1.0 - 0.12 * np.clip((b - IRIS_HALF_ANGLE) / 1.2, 0.0, 1.0)
        else:
            s = np.ones_like(b)
        shade.append(s.reshape(-1))
        nb, ng = p.shape[0], p.shape[1]
        for i in range(nb - 1):
            for k in range(ng):
                a0 = base + i * ng + k
                a1 = base + i * ng + (k + 1) % ng
                b0, b1 = a0 + ng, a1 + ng
                # outward (away from the centre) winding
                faces.append((a0, a1, b1))
                faces.append((a0, b1, b0))
        base += nb * ng
    f = np.array(faces, np.int64)
    v = np.concatenate(verts)
    # drop the degenerate fan at the apex (all of ring 0 is one point)
    tri = v[f]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = f[area > 1e-9]
    _orient_outward(v, f)
    return EyeballMesh(v, f, np.concatenate(regions), np.concatenate(shade))


def _orient_outward(v: F64, f: npt.NDArray[np.int64]) -> None:
    """Flip, in place, triangles whose normal points towards the eyeball's centre."""
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = np.einsum("ij,ij->i", n, tri.mean(axis=1)) < 0.0
    f[inward] = f[inward][:, ::-1]


def gaze_angles(weights: F64, left: bool) -> tuple[float, float]:
    """(yaw, pitch) in radians of one eye from the 52 weights: yaw towards +x (the
    subject's left), pitch up. ARKit's In/Out are relative to the nose."""
    side = "Left" if left else "Right"
    out_w = weights[INDEX["eyeLookOut" + side]]
    in_w = weights[INDEX["eyeLookIn" + side]]
    horizontal = GAZE_OUT_DEG * out_w - GAZE_IN_DEG * in_w  # away from the nose
    yaw = math.radians(horizontal if left else -horizontal)
    pitch = math.radians(
        GAZE_UP_DEG * weights[INDEX["eyeLookUp" + side]]
        - GAZE_DOWN_DEG * weights[INDEX["eyeLookDown" + side]]
    )
    return yaw, pitch


def gaze_rotation(yaw: float, pitch: float) -> F64:
    """Rotation taking the rest gaze (-z) to the gaze (yaw towards +x, pitch up): pitch
    about x first, then yaw about y (Listing-like for these small angles)."""
    cp, sp, cy, sy = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    # pitch up: -z turns towards -y
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, sp], [0.0, -sp, cp]])
    # yaw to +x: -z turns towards +x
    ry = np.array([[cy, 0.0, -sy], [0.0, 1.0, 0.0], [sy, 0.0, cy]])
    return ry @ rx


@dataclass(frozen=True)
class LidState:
    """Margin elevations (radians) of one eye at the middle of the opening, and where the
    upper lid's peak sits across (``peak_psi``)."""

    upper: float
    lower: float
    peak_psi: float


# Rest margins: the upper lid covers the top of the iris a little, the lower lid touches
# the bottom of it (elevations of the margin at the middle of the opening).
UPPER_REST = math.radians(21.0)
LOWER_REST = math.radians(-24.0)
CANTHUS_PHI = math.radians(1.0)


def lid_state(weights: F64, left: bool, opening: float = 1.0, blink_gain: float = 1.0) -> LidState:
    """The lids of one eye for the 52 weights: nonlinear in blink (the upper lid falls
    slowly at first, then fast, as a lid does), following gaze (the upper lid rides on the
    cornea: 0.8 of the pitch; the lower 0.4), raised by eyeWide, lowered by squint and
    cheekSquint pushing the lower lid up."""
    side = "Left" if left else "Right"
    blink = float(np.clip(weights[INDEX["eyeBlink" + side]] * blink_gain, 0.0, 1.0))
    squint = float(np.clip(weights[INDEX["eyeSquint" + side]], 0.0, 1.0))
    wide = float(np.clip(weights[INDEX["eyeWide" + side]], 0.0, 1.0))
    cheek = float(np.clip(weights[INDEX["cheekSquint" + side]], 0.0, 1.0))
    yaw, pitch = gaze_angles(weights, left)
    upper_open = UPPER_REST * opening + 0.8 * pitch + math.radians(13.0) * (1.0 - (1.0 - wide) ** 2)
    upper_open -= math.radians(5.0) * squint
    lower = LOWER_REST * opening + 0.4 * pitch - math.radians(3.0) * wide
    lower += math.radians(10.0) * squint + math.radians(6.0) * cheek + math.radians(4.0) * blink
    closed = lower - math.radians(4.0)  # the upper margin passes the lower: closed, overlapped
    ease = blink * blink * (3.0 - 2.0 * blink)  # smoothstep: slow start, fast middle
    upper = upper_open + (closed - upper_open) * ease
    return LidState(upper=upper, lower=min(lower, upper_open - math.radians(2.0)),
                    peak_psi=0.35 * yaw)  # fmt: skip


CANTHAL_TILT = math.radians(7.0)  # the outer corner sits higher than the inner one


def lid_vertices(state: LidState, upper: bool, left: bool) -> F64:
    """(N_LID_ROWS * N_LID_ACROSS, 3) lid shell vertices in the eye frame; row 0 is the
    margin, the last row the hidden edge. ``left``: the subject's left eye (its outer
    corner towards +x)."""
    psi = _PSI
    corner = _CORNER_LEFT if left else _CORNER_RIGHT
    d = psi - state.peak_psi
    rel = np.clip(d / (CANTHUS_PSI - np.sign(d) * state.peak_psi + 1e-9), -1.0, 1.0)
    bump = (1.0 - rel * rel) ** 1.2
    if upper:
        margin = (corner - math.radians(1.5)) + (state.upper - corner) * bump
        edge = np.full_like(psi, LID_HIDDEN_PHI)
        radius = UPPER_LID_RADIUS_MM
    else:
        margin = (corner + math.radians(1.5)) + (state.lower - corner) * bump
        edge = np.full_like(psi, -LID_HIDDEN_PHI)
        radius = LOWER_LID_RADIUS_MM
    phi = margin[None, :] + (edge - margin)[None, :] * _U
    r = radius - _ROUND  # the margin rows round in towards the globe
    cphi = np.cos(phi)
    p = np.empty((N_LID_ROWS, N_LID_ACROSS, 3))
    p[..., 0] = r * _SIN_PSI * cphi
    p[..., 1] = -r * np.sin(phi)
    p[..., 2] = -r * _COS_PSI * cphi
    return p.reshape(-1, 3)


_PSI = np.linspace(-LID_PSI_MAX, LID_PSI_MAX, N_LID_ACROSS)
_SIN_PSI, _COS_PSI = np.sin(_PSI)[None, :], np.cos(_PSI)[None, :]
_U = np.array([0.0, 0.03, 0.08, 0.18, 0.34, 0.55, 0.78, 1.0])[:, None]
_ROUND = 0.35 * (_U < 0.05)
_CORNER_LEFT = CANTHUS_PHI + 0.5 * CANTHAL_TILT * np.clip(_PSI / CANTHUS_PSI, -1.0, 1.0)
_CORNER_RIGHT = _CORNER_LEFT[::-1].copy()


def lid_faces(upper: bool) -> npt.NDArray[np.int64]:
    """Triangles of a lid grid, wound so their normals point away from the globe."""
    faces = []
    n = N_LID_ACROSS
    for i in range(N_LID_ROWS - 1):
        for k in range(n - 1):
            a, b, c, d = i * n + k, i * n + k + 1, (i + 1) * n + k, (i + 1) * n + k + 1
            faces.append((a, c, b) if upper else (a, b, c))
            faces.append((b, c, d) if upper else (b, d, c))
    return np.array(faces, np.int64)
