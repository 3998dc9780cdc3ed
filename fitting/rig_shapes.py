"""The 52 ARKit blendshapes of the generic rig, as displacement fields over its mesh (mm).

Each shape is an analytic field of the neutral positions: gaussian or ramp weights on the
region a shape's name speaks of, times a displacement of realistic size (a few mm, up to
about 45 mm at the chin for jawOpen). "Left" is the subject's left, which is +x in the head
frame (image right). A right shape is its left twin mirrored through x = 0: the mesh is
symmetric, so the mirrored field is evaluated at mirrored positions.

Mouth shapes treat the lip seam: a field is told which side of the mouth a vertex is on
(``MeshBuild.upper``), so the upper and lower seam copies, which share one position at
neutral, can move apart. Pocket vertices (inner lips, teeth, cavity) take the lip motion of
their seam column, fading with depth into the mouth, and the jaw's rotation on the lower
half of the loop.
"""

from __future__ import annotations

import numpy as np

from fitting.arkit import INDEX, N_BLENDSHAPES
from fitting.rig_mesh import (
    EYE_X_MM,
    EYE_Y_MM,
    JAW_HINGE_YZ_MM,
    JAW_OPEN_DEG,
    MOUTH_HALF_WIDTH_MM,
    POCKET_PROFILE_MM,
    MeshBuild,
    eye_lid_curves,
    smoothstep,
)


class _Ctx:
    """Per-vertex quantities shared by the fields; ``mirrored`` flips x for right shapes."""

    def __init__(self, b: MeshBuild, mirrored: bool) -> None:
        v = b.vertices
        sgn = -1.0 if mirrored else 1.0
        self.sgn = sgn
        self.x = v[:, 0] * sgn
        self.y = v[:, 1]
        self.z = v[:, 2]
        self.front = smoothstep(-40.0, -70.0, self.z) * (~b.is_pocket) + b.is_pocket
        self.upper = b.upper
        col = b.seam_of
        has = col >= 0
        seam = b.seam_mm
        # Where the mouth fields are evaluated: the seam point of the column for pocket vertices.
        self.mx = self.x.copy()
        self.my = self.y.copy()
        pk = b.is_pocket
        self.mx[pk] = seam[col[pk], 0] * sgn
        self.my[pk] = seam[col[pk], 1]
        loop_mm = float(np.sum(np.linalg.norm(np.diff(POCKET_PROFILE_MM, axis=0), axis=1)))
        depth = np.minimum(b.pocket_t, 1.0 - b.pocket_t) * loop_mm * b.pocket_scale
        self.decay = np.where(pk, np.exp(-np.maximum(depth, 0.0) / 5.0), 1.0)
        self.seam_y = np.where(has, seam[np.maximum(col, 0), 1], 52.0)
        self.is_pocket = pk
        corner_half = 0.5 * (abs(seam[0, 0]) + abs(seam[-1, 0]))
        self.hw = corner_half
        win = smoothstep(corner_half + 8.0, corner_half - 4.0, np.abs(self.mx))
        dy = self.my - self.seam_y
        self.lip_up = (
            self.upper * np.exp(-0.5 * ((dy + 5.0) / 6.0) ** 2) * win * self.front * self.decay
        )
        self.lip_low = (
            (1.0 - self.upper)
            * np.exp(-0.5 * ((dy - 6.0) / 7.0) ** 2)
            * win
            * self.front
            * self.decay
        )
        self.lip_up_wide = (
            self.upper * np.exp(-np.maximum(-dy, 0.0) / 9.0) * win * self.front * self.decay
        )
        self.lip_low_wide = (
            (1.0 - self.upper) * np.exp(-np.maximum(dy, 0.0) / 12.0) * win * self.front * self.decay
        )

    def blob(self, cx: float, cy: float, sx: float, sy: float, mouth: bool = False) -> np.ndarray:
        x, y = (self.mx, self.my) if mouth else (self.x, self.y)
        w = np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2)) * self.front
        return w * self.decay if mouth else w * (~self.is_pocket)

    def vec(
        self, w: np.ndarray, dx: float | np.ndarray, dy: float | np.ndarray, dz: float | np.ndarray
    ) -> np.ndarray:
        """w * (dx, dy, dz) in the unmirrored frame (dx is given in the mirrored one)."""
        d = np.zeros((w.size, 3))
        d[:, 0] = w * dx * self.sgn
        d[:, 1] = w * dy
        d[:, 2] = w * dz
        return d


def jaw_weight(b: MeshBuild) -> np.ndarray:
    """How much each vertex follows the jaw (0..1): hard across the lip seam, smooth elsewhere."""
    x, y, z = b.vertices.T
    ax = np.abs(x)
    line = 50.0 - 0.55 * np.maximum(ax - 24.0, 0.0)
    soft = 1.0 / (1.0 + np.exp(-(y - line) / 5.0))
    hard = 1.0 - b.upper
    m = np.where(
        b.is_pocket, 0.0, smoothstep(MOUTH_HALF_WIDTH_MM - 5.0, MOUTH_HALF_WIDTH_MM + 6.0, ax)
    )
    j = (1.0 - m) * hard + m * soft
    j = j * (1.0 - smoothstep(105.0, 150.0, y)) * smoothstep(30.0, -20.0, z)
    j[b.is_pocket] = 1.0 - b.upper[b.is_pocket]
    return j


def jaw_open_delta(b: MeshBuild) -> np.ndarray:
    """The chord of a JAW_OPEN_DEG rotation about the hinge axis, weighted by jaw_weight."""
    a = np.radians(JAW_OPEN_DEG)
    hy, hz = JAW_HINGE_YZ_MM
    ry, rz = b.vertices[:, 1] - hy, b.vertices[:, 2] - hz
    d = np.zeros_like(b.vertices)
    d[:, 1] = ry * np.cos(a) - rz * np.sin(a) - ry
    d[:, 2] = ry * np.sin(a) + rz * np.cos(a) - rz
    return d * jaw_weight(b)[:, None]


def mouth_close_from_jaw(b: MeshBuild, jaw_open_mm: np.ndarray) -> np.ndarray:
    """mouthClose for a given jawOpen field: at jawOpen = mouthClose = 1 the lips meet exactly.

    The lower lip takes back 65% of the seam gap that ``jaw_open_mm`` opens, the upper lip
    comes down the other 35%, both fading away from the seam.
    """
    gap = jaw_open_mm[b.seam_lower] - jaw_open_mm[b.seam_upper]  # (M,3), zero at the corners
    col = b.seam_of
    has = col >= 0
    g = np.where(has[:, None], gap[np.maximum(col, 0)], 0.0)
    ctx = _Ctx(b, mirrored=False)
    dy = ctx.my - ctx.seam_y
    f_low = (1.0 - b.upper) * np.exp(-np.maximum(dy, 0.0) / 9.0) * ctx.decay
    f_up = b.upper * np.exp(-np.maximum(-dy, 0.0) / 7.0) * ctx.decay
    f_low[b.seam_lower] = 1.0
    f_up[b.seam_upper] = 1.0
    # Exact closure at the seam copies (the corner copies are shared and carry no gap).
    out = g * (-0.65 * f_low + 0.35 * f_up)[:, None]
    out[b.seam_lower] = -0.65 * gap
    out[b.seam_upper] = 0.35 * gap
    return out


def _eye_fields(c: _Ctx) -> dict[str, np.ndarray]:
    """The left eye's (+x) seven shapes in the (possibly mirrored) frame."""
    x, y = c.x, c.y
    u, top, bot = eye_lid_curves(x, EYE_X_MM)
    skin = c.front * (~c.is_pocket)
    lateral = smoothstep(1.35, 1.0, np.abs(u)) * skin
    above = top - y
    below = y - bot
    m_up = lateral * (above >= -0.3) * np.where(above < 2.0, 1.0, np.exp(-(above - 2.0) / 7.0))
    m_low = lateral * (below >= -0.3) * np.where(below < 1.5, 1.0, np.exp(-(below - 1.5) / 5.0))
    opening = bot - top
    s = np.clip(1.0 - u * u, 0.0, 1.0)
    inside = (np.abs(u) < 1.0) & (y > top) & (y < bot)
    ball = inside * np.exp(-0.5 * ((x - EYE_X_MM) ** 2 + (y - EYE_Y_MM) ** 2) / 5.0**2) * skin
    cheek = c.blob(35.0, 4.0, 11.0, 7.0)
    return {
        # The upper lid's edge lands 0.8 mm above the neutral lower lid, its margin band (with
        # the lash line painted on it) keeping its width; the lower lid's band rises to meet it.
        "eyeBlink": c.vec(m_up, 0.0, opening - 0.8, -2.5 * s)
        + c.vec(m_low, 0.0, np.where(below < 1.5, -below, -1.5) - 0.8, 0.0),
        "eyeLookDown": c.vec(m_up, 0.0, 2.2, 0.0) + c.vec(ball, 0.0, 1.0, 0.0),
        "eyeLookUp": c.vec(m_up, 0.0, -1.8, 0.0) + c.vec(ball, 0.0, -1.0, 0.0),
        "eyeLookIn": c.vec(ball, -1.2, 0.0, 0.0) + c.vec(m_up, -0.3, 0.0, 0.0),
        "eyeLookOut": c.vec(ball, 1.2, 0.0, 0.0) + c.vec(m_up, 0.3, 0.0, 0.0),
        "eyeSquint": c.vec(m_low, 0.0, -2.5, -0.5)
        + c.vec(m_up, 0.0, 1.5, 0.0)
        + c.vec(cheek, 0.0, -1.5, -0.5),
        "eyeWide": c.vec(m_up, 0.0, -3.0, -0.3) + c.vec(m_low, 0.0, 1.0, 0.0),
    }


def _left_fields(c: _Ctx) -> dict[str, np.ndarray]:
    """Every left shape (eyes, mouth corners, brows, cheek, nose) in the mirrored-able frame."""
    out = {k + "Left": v for k, v in _eye_fields(c).items()}
    hw, sy = c.hw, 51.0
    corner = c.blob(hw, sy, 10.0, 9.0, mouth=True)
    corner_big = c.blob(hw, sy, 14.0, 12.0, mouth=True)
    cheek = c.blob(38.0, 22.0, 13.0, 11.0)
    side = smoothstep(-6.0, 10.0, c.mx) * c.front
    out["mouthSmileLeft"] = c.vec(corner, 4.0, -6.0, 3.0) + c.vec(cheek, 0.0, -2.5, -1.5)
    out["mouthFrownLeft"] = c.vec(corner, 0.5, 5.0, 0.5)
    out["mouthDimpleLeft"] = c.vec(c.blob(hw, sy, 8.0, 7.0, mouth=True), 2.5, 0.0, 4.0)
    out["mouthStretchLeft"] = c.vec(corner_big, 6.0, 2.5, 1.5)
    out["mouthPressLeft"] = c.vec(c.lip_up * side, 0.0, 1.5, 1.5) + c.vec(
        c.lip_low * side, 0.0, -1.5, 1.5
    )
    out["mouthLowerDownLeft"] = c.vec(c.lip_low_wide * side, 0.0, 5.0, -1.0)
    out["mouthUpperUpLeft"] = c.vec(c.lip_up_wide * side, 0.0, -5.0, -1.0)
    out["browDownLeft"] = c.vec(c.blob(31.0, -36.0, 15.0, 8.0), -2.0, 5.0, -0.5)
    out["browOuterUpLeft"] = c.vec(c.blob(46.0, -36.0, 10.0, 9.0), 0.0, -6.0, 0.0)
    out["cheekSquintLeft"] = c.vec(c.blob(36.0, 2.0, 12.0, 8.0), 0.0, -4.0, -1.0)
    out["noseSneerLeft"] = c.vec(c.blob(11.0, 18.0, 6.0, 9.0), 0.0, -4.0, -1.0) + c.vec(
        c.lip_up_wide * smoothstep(0.0, 8.0, c.mx), 0.0, -1.0, 0.0
    )
    return out


def _symmetric_fields(b: MeshBuild, c: _Ctx, jaw_open: np.ndarray) -> dict[str, np.ndarray]:
    j = jaw_weight(b)
    lips = c.lip_up + c.lip_low
    funnel = np.exp(-0.5 * (c.mx / 10.0) ** 2)
    mouth = c.blob(0.0, 52.0, 22.0, 14.0, mouth=True)
    chin = c.blob(0.0, 80.0, 16.0, 12.0)
    out = {
        "jawOpen": jaw_open,
        "jawForward": c.vec(j, 0.0, 0.0, -7.0),
        "jawLeft": c.vec(j, 7.0, 0.0, 0.0),
        "jawRight": c.vec(j, -7.0, 0.0, 0.0),
        "mouthClose": mouth_close_from_jaw(b, jaw_open),
        # A funnel: lips forward, corners in, and a round opening in the middle.
        "mouthFunnel": c.vec(lips, -0.28 * c.mx, 0.0, -6.0)
        + c.vec(c.lip_up_wide * funnel, 0.0, -4.0, -1.0)
        + c.vec(c.lip_low_wide * funnel, 0.0, 5.0, -1.0),
        "mouthPucker": c.vec(lips, -0.35 * c.mx, 0.0, -8.0),
        "mouthLeft": c.vec(mouth, 7.0, 0.0, 0.0),
        "mouthRight": c.vec(mouth, -7.0, 0.0, 0.0),
        "mouthRollLower": c.vec(c.lip_low, 0.0, -1.5, 4.5),
        "mouthRollUpper": c.vec(c.lip_up, 0.0, 1.5, 4.5),
        "mouthShrugLower": c.vec(c.lip_low + chin, 0.0, -4.0, -2.0),
        "mouthShrugUpper": c.vec(c.lip_up, 0.0, -3.0, -1.5),
        "browInnerUp": c.vec(
            c.blob(16.0, -38.0, 10.0, 9.0) + c.blob(-16.0, -38.0, 10.0, 9.0), 0.0, -7.0, 0.0
        ),
        "cheekPuff": c.vec(c.blob(42.0, 42.0, 15.0, 15.0), 4.4, 0.8, -6.6)
        + c.vec(c.blob(-42.0, 42.0, 15.0, 15.0), -4.4, 0.8, -6.6),
    }
    tongue = np.where(
        b.is_pocket & (b.pocket_index > 10.0),
        smoothstep(10.0, 12.5, b.pocket_index)
        * smoothstep(14.0, 13.3, b.pocket_index)
        * np.exp(-0.5 * (c.mx / 11.0) ** 2),
        0.0,
    )
    # The tip (front of the floor) comes up more than the back, so the tongue faces the camera.
    tip = np.clip((b.pocket_index - 11.0) / 2.5, 0.0, 1.0)
    out["tongueOut"] = c.vec(tongue, 0.0, -4.0 - 12.0 * tip, -22.0 - 14.0 * tip) + c.vec(
        c.lip_low_wide, 0.0, 3.0, 0.0
    )
    return out


def build_deltas(b: MeshBuild, jaw_open: np.ndarray | None = None) -> np.ndarray:
    """(52, V, 3) float32 displacement fields in ARKit order."""
    left_ctx = _Ctx(b, mirrored=False)
    right_ctx = _Ctx(b, mirrored=True)
    jo = jaw_open_delta(b) if jaw_open is None else jaw_open
    fields: dict[str, np.ndarray] = {}
    fields.update(_left_fields(left_ctx))
    fields.update({k.replace("Left", "Right"): v for k, v in _left_fields(right_ctx).items()})
    fields.update(_symmetric_fields(b, left_ctx, jo))
    deltas = np.zeros((N_BLENDSHAPES, b.vertices.shape[0], 3), dtype=np.float32)
    for name, d in fields.items():
        deltas[INDEX[name]] = d
    missing = [n for n, i in INDEX.items() if not np.any(deltas[i])]
    if missing:
        raise AssertionError(f"blendshapes without a field: {missing}")
    return deltas
