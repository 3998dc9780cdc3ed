"""The sim face's parts and topology, built for one identity.

The skin is a lofted surface: rows from the crown to the neck, each a closed section
through three profiles (the front and back mid-lines and the side), columns at fixed
azimuth, denser over the face. Relief (nose, brow ridge, cheekbones, lips, chin) is a
height field over the front. One row is the lip seam: it is doubled, the upper and lower
copies meet at the corners and, between them, each lip turns into the mouth as three inner
rows, so the lips part into an opening with lips of their own thickness. Around each eye
the skin is pushed behind the eye's sphere inside an almond, so the lid shells and the
eyeball show there (``sim.face.eyes``). Behind the lips: a mouth cavity (wound inwards),
upper and lower teeth on arches, and a tongue.

Everything is in the head frame (mm): origin between the ears, x right (the subject's
left), y down, z away from the camera (the face looks to -z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.interpolate import PchipInterpolator

from sim.face import eyes
from sim.face.identity import Identity, palette
from sim.face.regions import Region

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

N_ROWS = 104  # skin rows, crown to neck (plus the doubled seam and the inner lip rows)
N_COLS = 116  # skin columns around the head
INNER_LIP = ((-0.9, 2.2), (-2.2, 4.6), (-3.8, 7.5))  # (dy, dz) of the upper inner rows, mm

# Profiles by the row parameter h (0 crown .. 1 neck base): the front and back mid-lines
# (y, z) and the side (half-width W, y, z), before identity scaling.
H_KNOTS = (0.0, 0.10, 0.20, 0.30, 0.36, 0.42, 0.48, 0.53, 0.57, 0.62, 0.66, 0.70, 0.76, 0.84, 1.0)
FRONT_Y = (-126, -116, -94, -60, -38, -20, 8, 38, 52, 64, 78, 94, 106, 114, 190)
FRONT_Z = (4, -46, -82, -99, -101, -97, -97, -98, -97, -95, -91, -86, -68, -46, -44)
SIDE_W = (0, 46, 65, 74, 76, 77, 77, 74, 70, 66, 61, 57, 54, 53, 53)
SIDE_Y = (-126, -114, -93, -62, -40, -20, 6, 32, 46, 60, 74, 90, 104, 114, 190)
SIDE_Z = (4, 4, 0, -4, -7, -9, -11, -12, -12, -8, -4, 2, 8, 8, 8)
BACK_Y = (-126, -121, -104, -80, -60, -40, -15, 10, 25, 40, 55, 70, 90, 110, 190)
BACK_Z = (4, 44, 77, 94, 98, 98, 94, 85, 76, 66, 58, 54, 50, 48, 48)

MOUTH_Y = 52.0  # the lip seam at the front, before the length scaling
EYE_Y = -21.0
BROW_Y = -40.0


def smoothstep(e0: float, e1: float, x: npt.ArrayLike) -> F64:
    t = np.clip((np.asarray(x, dtype=np.float64) - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def gauss2(x: F64, y: F64, x0: float, y0: float, sx: float, sy: float) -> F64:
    return np.exp(-(((x - x0) / sx) ** 2) - ((y - y0) / sy) ** 2)


@dataclass
class Part:
    """One part: vertices (neutral), triangles (local ids), a material per vertex and an
    albedo multiplier per vertex (skin variation, iris pattern)."""

    name: str
    vertices: F64
    faces: I64
    regions: npt.NDArray[np.uint8]
    shade: F64 = field(default_factory=lambda: np.zeros(0))
    hair_cover: F64 = field(default_factory=lambda: np.zeros(0))  # brow/beard hair over it

    def __post_init__(self) -> None:
        if self.shade.size == 0:
            self.shade = np.ones(self.vertices.shape[0])
        if self.hair_cover.size == 0:
            self.hair_cover = np.zeros(self.vertices.shape[0])


@dataclass
class SkinLayout:
    """Where things are on the skin (vertex ids into the skin part)."""

    grid: I64  # (rows, cols) vertex id of each grid node (welded nodes share ids)
    seam_upper: I64  # (M,) ids along the upper lip's seam, mouth-span columns, by x
    seam_lower: I64  # (M,) the lower lip's seam, same columns
    lip_side: F64  # (V,) -1 upper lip body, +1 lower lip body, 0 elsewhere
    lip_column: I64  # (V,) index into seam_* of the vertex's column (-1 outside the span)
    below_seam_mm: F64  # (V,) signed distance below the seam along the column (mm)
    front: F64  # (V,) 1 on the face, 0 at the back of the head


@dataclass
class FaceMesh:
    """All parts of one face, concatenated; ``part_slices`` gives each part's vertex range."""

    identity: Identity
    vertices: F64
    faces: I64
    regions: npt.NDArray[np.uint8]
    shade: F64
    albedo_bgr: F64  # (V, 3) sRGB albedo per vertex
    part_slices: dict[str, slice]
    skin: SkinLayout
    eye_centres: F64  # (2, 3): right eye (-x) then left eye (+x)
    mouth_corner_x: float
    mouth_y: float
    eyeball_local: eyes.EyeballMesh
    landmark_ids: I64 = field(default_factory=lambda: np.zeros(0, np.int64))


# --------------------------------------------------------------------------- skin


def _profiles(idn: Identity) -> dict[str, PchipInterpolator]:
    lower = np.asarray(H_KNOTS) > 0.45
    jaw = np.where(np.asarray(H_KNOTS) > 0.55, idn.jaw_width, 1.0)

    def length(y: tuple[float, ...]) -> F64:
        a = np.asarray(y, float)
        return np.where(a > EYE_Y, EYE_Y + (a - EYE_Y) * idn.length, a)

    fz = np.asarray(FRONT_Z, float).copy()
    fz[10:12] -= idn.chin_projection_mm  # chin forward (more negative z)
    sw = np.asarray(SIDE_W, float) * idn.width * jaw
    sw[lower] *= 1.0 + 0.03 * idn.cheek_fullness
    h = np.asarray(H_KNOTS)
    return {
        "fy": PchipInterpolator(h, length(FRONT_Y)),
        "fz": PchipInterpolator(h, fz),
        "sw": PchipInterpolator(h, sw),
        "sy": PchipInterpolator(h, length(SIDE_Y)),
        "sz": PchipInterpolator(h, SIDE_Z),
        "by": PchipInterpolator(h, length(BACK_Y)),
        "bz": PchipInterpolator(h, BACK_Z),
    }


def _row_params(prof: dict[str, PchipInterpolator], mouth_y: float) -> tuple[F64, int]:
    """Row parameters h, dense over the face, with one row exactly on the lip seam."""
    v = np.linspace(0.0, 1.0, N_ROWS)
    h = np.interp(v, (0.0, 0.16, 0.86, 1.0), (0.0, 0.27, 0.74, 1.0))
    fine = np.linspace(0.45, 0.65, 4001)
    h_mouth = float(fine[np.argmin(np.abs(prof["fy"](fine) - mouth_y))])
    k = int(np.argmin(np.abs(h - h_mouth)))
    h[k] = h_mouth
    return h, k


def _col_angles() -> F64:
    u = np.linspace(-1.0, 1.0, N_COLS, endpoint=False)
    return math.pi * (0.42 * u + 0.58 * u**3)


def _section(prof: dict[str, PchipInterpolator], h: F64, alpha: F64) -> F64:
    """Points (len(h), len(alpha), 3) of the loft."""
    c, s = np.cos(alpha)[None, :], np.sin(alpha)[None, :]
    hh = h[:, None]
    fy, fz = prof["fy"](hh), prof["fz"](hh)
    sw, sy, sz = prof["sw"](hh), prof["sy"](hh), prof["sz"](hh)
    by, bz = prof["by"](hh), prof["bz"](hh)
    front = c >= 0.0
    cc = np.abs(c)
    # a flatter front (a face is not an ellipse): the cosine raised to a power < 1
    # ...and narrower towards the chin (the jaw's V seen from below)
    power = np.interp(hh, (0.0, 0.5, 0.6, 0.7, 0.8, 1.0), (0.8, 0.8, 1.05, 1.5, 1.2, 1.0))
    cf = np.power(cc, np.where(front, power, 1.0))
    y = np.where(front, fy, by) * c * c + sy * s * s
    z = sz + cf * np.where(front, fz - sz, bz - sz)
    x = sw * s
    return np.stack([np.broadcast_to(x, y.shape), y, z], axis=-1)


def _relief(idn: Identity, x: F64, y: F64, mouth_y: float) -> F64:
    """Height of the face's relief towards the camera (mm) at frontal (x, y)."""
    a = idn.asymmetry
    # nose: a ridge whose height and width follow y, from the nasion to the tip, then the
    # columella falls to the lip; alae either side of the tip
    ny = EYE_Y + (y - EYE_Y) / idn.nose_length
    xn = x - a.nose_dx_mm * smoothstep(-20.0, 25.0, y)
    knots = (-34.0, -20.0, -5.0, 10.0, 21.0, 27.0, 31.0, 36.0, 42.0)
    height = np.interp(ny, knots, (0.0, 2.5, 7.5, 15.5, 23.0, 22.0, 11.0, 2.0, 0.0))
    width = np.interp(ny, knots, (9.0, 6.5, 6.5, 7.5, 9.0, 9.5, 10.0, 11.0, 11.0)) * idn.nose_width
    h = idn.nose_projection * height * np.exp(-((xn / width) ** 2))
    for sx in (-1.0, 1.0):
        h += 6.0 * idn.nose_width * gauss2(xn, ny, sx * 12.5 * idn.nose_width, 26.0, 5.0, 5.0)
    h += 4.0 * np.exp(-(((y - BROW_Y + 2.0) / 8.0) ** 2)) * smoothstep(62.0, 40.0, np.abs(x))
    for sx in (-1.0, 1.0):
        h -= 4.5 * gauss2(x, y, sx * idn.eye_half_spacing_mm, EYE_Y + 2.0, 15.0, 11.0)
        h += (3.5 + 2.0 * idn.cheek_fullness) * gauss2(x, y, sx * 44.0, 8.0, 16.0, 14.0)
        h += 1.5 * idn.cheek_fullness * gauss2(x, y, sx * 38.0, 40.0, 14.0, 14.0)
        # age: a nasolabial groove and jowls
        d = (np.abs(x) - (15.0 + 0.55 * (y - 25.0))) * sx
        fold = np.exp(-((d / 2.5) ** 2)) * smoothstep(20.0, 32.0, y) * smoothstep(70.0, 55.0, y)
        h -= (0.6 + 1.8 * idn.age) * fold * (np.sign(x) == sx)
    m = mouth_y
    mw = idn.mouth_half_width_mm
    lip_x = smoothstep(mw + 3.0, mw - 6.0, np.abs(x))
    h += (3.5 + 0.3 * idn.lip_upper_mm) * np.exp(-(((y - (m - 3.5)) / 5.5) ** 2)) * lip_x
    h += (3.0 + 0.3 * idn.lip_lower_mm) * np.exp(-(((y - (m + 4.5)) / 6.0) ** 2)) * lip_x
    h -= 2.0 * gauss2(x, y, 0.0, m + 15.0, 16.0, 4.0)
    h += 3.0 * gauss2(x, y, 0.0, m + 38.0, 14.0, 9.0)
    return h


def vermilion(idn: Identity, x: F64, mouth_y: float) -> tuple[F64, F64]:
    """Heights (mm) of the upper and lower vermilion above and below the seam at x."""
    mw = idn.mouth_half_width_mm
    t = np.clip(np.abs(x) / mw, 0.0, 1.0)
    upper = idn.lip_upper_mm * (1.0 - t**2.2) * (1.0 - 0.18 * np.exp(-((x / 3.0) ** 2)))
    upper *= 1.0 + 0.12 * np.exp(-(((np.abs(x) - 6.0) / 4.0) ** 2))  # Cupid's bow
    lower = idn.lip_lower_mm * (1.0 - t**2.0)
    return upper, lower


def build_skin(idn: Identity) -> tuple[Part, SkinLayout, F64, float]:
    """The skin part, its layout, the eye centres and the mouth's corner x."""
    prof = _profiles(idn)
    mouth_y = EYE_Y + (MOUTH_Y - EYE_Y) * idn.length
    h, k_seam = _row_params(prof, mouth_y)
    alpha = _col_angles()
    grid = _section(prof, h, alpha)  # (R, C, 3)
    front = np.clip(np.cos(alpha), 0.0, 1.0)[None, :] ** 0.5
    gx, gy = grid[..., 0], grid[..., 1]
    grid[..., 2] -= _relief(idn, gx, gy, mouth_y) * front
    # per-side heights: the left mouth corner and eye (+x) moved by the asymmetry
    a = idn.asymmetry
    grid[..., 1] += a.mouth_dy_mm * gauss2(gx, gy, idn.mouth_half_width_mm, mouth_y, 12.0, 10.0)
    seam = grid[k_seam].copy()
    mw = idn.mouth_half_width_mm
    span = (np.abs(seam[:, 0]) < mw) & (np.cos(alpha) > 0.5)
    taper = np.sqrt(np.clip(1.0 - (seam[:, 0] / mw) ** 2, 0.0, 1.0))
    # rows: 0..k_seam (upper, seam_U last), 3 upper inner, 3 lower inner, seam_L, the rest
    rows = [grid[: k_seam + 1]]
    for dy, dz in INNER_LIP:
        rows.append((seam + np.stack([0 * taper, dy * taper, dz * taper], -1))[None])
    for dy, dz in INNER_LIP[::-1]:
        rows.append((seam + np.stack([0 * taper, -dy * taper, dz * taper], -1))[None])
    rows.append(seam[None])
    rows.append(grid[k_seam + 1 :])
    pos = np.concatenate(rows)  # (R + 7, C, 3)
    n_r, n_c = pos.shape[:2]
    ku = k_seam  # upper seam row
    inner_rows = list(range(ku + 1, ku + 7))
    kl = ku + 7  # lower seam row
    ids = np.arange(n_r * n_c).reshape(n_r, n_c)
    # weld: outside the mouth span the inner rows and the lower seam are the upper seam
    for r in (*inner_rows, kl):
        ids[r, ~span] = ids[ku, ~span]
    ids[0, :] = ids[0, 0]  # the crown is one point
    faces = []
    for r in range(n_r - 1):
        if r == ku + 3:  # between the two inner folds: the mouth opening, no triangles
            continue
        a0, a1 = ids[r], ids[r + 1]
        b0, b1 = np.roll(a0, -1), np.roll(a1, -1)
        faces.append(np.stack([a0, a1, b0], -1))
        faces.append(np.stack([b0, a1, b1], -1))
    f = np.concatenate(faces)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    flat = pos.reshape(-1, 3)
    used = np.unique(f)
    remap = -np.ones(flat.shape[0], np.int64)
    remap[used] = np.arange(used.size)
    verts = flat[used].copy()
    f = remap[f]
    grid_ids = remap[ids]

    # the lips' layout
    nv = verts.shape[0]
    lip_side = np.zeros(nv)
    lip_col = -np.ones(nv, np.int64)
    below = np.zeros(nv)
    span_cols = np.flatnonzero(span)
    span_cols = span_cols[np.argsort(seam[span_cols, 0])]
    col_of = -np.ones(n_c, np.int64)
    col_of[span_cols] = np.arange(span_cols.size)
    # arc length along each column from the seam (negative above)
    for r in range(n_r):
        vid = grid_ids[r]
        if r <= ku:
            d = -np.linalg.norm(np.diff(pos[r : ku + 1], axis=0), axis=-1).sum(axis=0)
        elif r >= kl:
            d = np.linalg.norm(np.diff(pos[kl : r + 1], axis=0), axis=-1).sum(axis=0)
        else:
            d = np.zeros(n_c)
        below[vid] = d
        side = -1.0 if r <= ku + 3 else 1.0
        lip_side[vid[span]] = side
        lip_col[vid[span]] = col_of[span]
    # welded vertices (outside the span) are no lip body
    seam_u = grid_ids[ku, span_cols]
    seam_l = grid_ids[kl, span_cols]
    lip_side[grid_ids[ku, ~span]] = 0.0

    skin_front = np.clip(-verts[:, 2] / 60.0, 0.0, 1.0)
    # the eyes: centres behind the skin so the lid shells bulge from an almond-shaped socket
    centres = []
    for sx in (-1.0, 1.0):
        ex = sx * idn.eye_half_spacing_mm
        ey = EYE_Y + (a.eye_dy_mm if sx > 0 else 0.0)
        near = np.argmin(
            (verts[:, 0] - ex) ** 2 + (verts[:, 1] - ey) ** 2 + 1e3 * (verts[:, 2] > -40)
        )
        centres.append((ex, ey, verts[near, 2] + eyes.UPPER_LID_RADIUS_MM - 4.0))
    c = np.array(centres)
    for e in c:
        d = verts - e
        # wider towards the nose: the inner corner reaches further from the pupil
        half_width = np.where(d[:, 0] * np.sign(e[0]) < 0.0, 17.0, 15.6)
        inside = smoothstep(
            1.15, 0.9, np.hypot(d[:, 0] / half_width, d[:, 1] / (8.4 * idn.eye_opening))
        )
        inside *= d[:, 2] < 2.0
        rho2 = d[:, 0] ** 2 + d[:, 1] ** 2
        back = e[2] - np.sqrt(np.clip((eyes.UPPER_LID_RADIUS_MM + 0.7) ** 2 - rho2, 0.0, None))
        push = np.clip(back - verts[:, 2], 0.0, None)
        verts[:, 2] += inside * push
    regions = np.zeros(nv, np.uint8)
    layout = SkinLayout(
        grid=grid_ids, seam_upper=seam_u, seam_lower=seam_l, lip_side=lip_side,
        lip_column=lip_col, below_seam_mm=below, front=skin_front,
    )  # fmt: skip
    part = Part("skin", verts, f, regions)
    _paint_skin(idn, part, layout, c, mouth_y, ku, kl, grid_ids, inner_rows)
    return part, layout, c, float(mw)


def _paint_skin(
    idn: Identity,
    part: Part,
    layout: SkinLayout,
    eye_c: F64,
    mouth_y: float,
    ku: int,
    kl: int,
    grid_ids: I64,
    inner_rows: list[int],
) -> None:
    """Materials and albedo variation of the skin: lips, brows, nostrils, inner lips,
    age shadows, cheeks, facial hair."""
    v = part.vertices
    x, y = v[:, 0], v[:, 1]
    reg = part.regions
    shade = part.shade
    up, lo = vermilion(idn, x, mouth_y)
    d = layout.below_seam_mm
    span = layout.lip_side != 0
    lips = span & (((d <= 0) & (-d < up)) | ((d >= 0) & (d < lo)))
    reg[lips] = Region.LIPS
    # inner lip rows: the first is lip, the deeper ones the mouth's lining
    for k, r in enumerate(inner_rows):
        ids = grid_ids[r]
        ids = ids[layout.lip_side[ids] != 0]
        depth = k if k < 3 else 5 - k
        reg[ids] = Region.LIPS if depth == 0 else Region.MOUTH_INTERIOR
    # brows: a band over each eye, thicker inside, arching
    a = idn.asymmetry
    for sx, e in zip((-1.0, 1.0), eye_c, strict=False):
        rel = (x - e[0]) * sx  # outward positive
        by = BROW_Y + idn.brow_height_mm + (a.brow_dy_mm if sx > 0 else 0.0)
        centre = by - 3.0 * (1.0 - ((rel + 2.0) / 20.0) ** 2)
        thick = idn.brow_thickness_mm * np.interp(
            rel, (-20.0, -12.0, 0.0, 16.0, 24.0), (0.0, 1.2, 1.0, 0.6, 0.0)
        )
        cover = smoothstep(thick / 2.0 + 1.2, thick / 2.0 - 0.8, np.abs(y - centre))
        cover *= (v[:, 2] < -60.0) * smoothstep(-20.0, -15.0, rel) * smoothstep(25.0, 19.0, rel)
        part.hair_cover[:] = np.maximum(part.hair_cover, 0.92 * cover)
        reg[cover > 0.5] = Region.BROW
    # nostrils: under the nose tip, either side of the columella
    for sx in (-1.0, 1.0):
        nx = sx * 6.5 * idn.nose_width + a.nose_dx_mm
        ny = EYE_Y + (29.0 - EYE_Y) * idn.nose_length
        on = ((x - nx) / (3.2 * idn.nose_width)) ** 2 + ((y - ny) / 2.0) ** 2 < 1.0
        reg[on & (v[:, 2] < -80.0)] = Region.NOSTRIL
    # albedo variation: rosy cheeks and lips' edge, age shadows under the eyes and in folds
    for sx, e in zip((-1.0, 1.0), eye_c, strict=False):
        shade *= 1.0 - (0.05 + 0.12 * idn.age) * gauss2(x, y, e[0], e[1] + 9.0, 10.0, 4.0)
        shade *= 1.0 + 0.03 * gauss2(x, y, sx * 42.0, 20.0, 14.0, 12.0)
    rng = np.random.default_rng(np.random.PCG64([0x51FACE, idn.seed, 9]))
    shade *= 1.0 + 0.025 * rng.standard_normal(shade.size)  # mottling
    if idn.facial_hair != "none":
        beard = smoothstep(mouth_y - 18.0, mouth_y - 2.0, y + 0.35 * np.abs(x)) * smoothstep(
            -15.0, -40.0, v[:, 2]
        )
        beard *= (
            smoothstep(70.0, 50.0, np.abs(x)) * (reg == Region.SKIN) * smoothstep(118.0, 100.0, y)
        )
        moustache = gauss2(x, y, 0.0, mouth_y - 8.0, 22.0, 4.0)
        cover = np.clip(np.maximum(beard * (y > mouth_y - 6.0), moustache), 0.0, 1.0)
        cover *= 1.0 - 0.8 * gauss2(x, y, 0.0, mouth_y + 20.0, 5.0, 6.0) * (
            idn.facial_hair == "stubble"
        )
        density = 0.22 if idn.facial_hair == "stubble" else 0.7
        # patchy: hair grows in tufts, thinner at the cheeks' edge
        tufts = np.clip(1.0 + 0.35 * rng.standard_normal(cover.size), 0.3, 1.5)
        cover = cover * smoothstep(0.0, 0.6, cover) * tufts
        skin_like = (reg == Region.SKIN) | (reg == Region.BEARD)
        part.hair_cover[:] = np.maximum(
            part.hair_cover, np.clip(cover * density, 0.0, 0.9) * skin_like
        )
        reg[(cover * density > 0.35) & (reg == Region.SKIN)] = Region.BEARD


# --------------------------------------------------------------------------- inner parts


def _ellipsoid(
    centre: tuple[float, float, float], radii: tuple[float, float, float], n_lat: int, n_lon: int,
    inward: bool = False, top_only: bool = False,
) -> tuple[F64, I64]:  # fmt: skip
    lat = np.linspace(0.0, math.pi / 2 if top_only else math.pi, n_lat)
    lon = np.linspace(0.0, 2 * math.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    # the pole on -y (up), so top_only keeps the upper half
    p = np.stack([np.sin(la) * np.cos(lo), -np.cos(la), np.sin(la) * np.sin(lo)], -1)
    v = (p * np.asarray(radii) + np.asarray(centre)).reshape(-1, 3)
    ids = np.arange(n_lat * n_lon).reshape(n_lat, n_lon)
    ids[0, :] = ids[0, 0]
    faces = []
    for r in range(n_lat - 1):
        a0, a1 = ids[r], ids[r + 1]
        b0, b1 = np.roll(a0, -1), np.roll(a1, -1)
        faces += [np.stack([a0, a1, b0], -1), np.stack([b0, a1, b1], -1)]
    f = np.concatenate(faces)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    c = np.asarray(centre)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.einsum("ij,ij->i", n, tri.mean(axis=1) - c) > 0.0
    flip = out if inward else ~out
    f[flip] = f[flip][:, ::-1]
    used = np.unique(f)
    remap = -np.ones(v.shape[0], np.int64)
    remap[used] = np.arange(used.size)
    return v[used], remap[f]


def _arch_strip(
    centre_z: float,
    radius_x: float,
    radius_z: float,
    y0: float,
    y1: float,
    n: int = 26,
    rows: int = 3,
) -> tuple[F64, I64]:
    """A band on an elliptic arch (a row of teeth), facing out of the arch."""
    ang = np.linspace(-math.radians(80.0), math.radians(80.0), n)
    ys = np.linspace(y0, y1, rows)
    x = radius_x * np.sin(ang)
    z = centre_z - radius_z * np.cos(ang)
    v = np.array([(xi, yi, zi) for yi in ys for xi, zi in zip(x, z, strict=False)], float)
    faces = []
    for r in range(rows - 1):
        for k in range(n - 1):
            a, b, c, d = r * n + k, r * n + k + 1, (r + 1) * n + k, (r + 1) * n + k + 1
            faces += [(a, c, b), (b, c, d)]
    f = np.array(faces, np.int64)
    tri = v[f]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outward = tri.mean(axis=1) - np.array([0.0, 0.0, centre_z])
    outward[:, 1] = 0.0
    flip = np.einsum("ij,ij->i", nrm, outward) < 0.0
    f[flip] = f[flip][:, ::-1]
    return v, f


def build_mouth(idn: Identity, skin: Part, layout: SkinLayout, mouth_y: float) -> list[Part]:
    """The cavity, teeth and tongue, placed behind the subject's lips."""
    seam_z = float(np.min(skin.vertices[layout.seam_upper, 2]))  # the lips' front
    mw = idn.mouth_half_width_mm
    back = seam_z + 10.0  # the inner folds reach about 7.5 mm in
    parts = []
    v, f = _ellipsoid(
        (0.0, mouth_y + 2.0, back + 16.0), (mw + 6.0, 17.0, 20.0), 14, 24, inward=True
    )
    parts.append(Part("cavity", v, f, np.full(v.shape[0], Region.MOUTH_INTERIOR, np.uint8),
                      0.55 + 0.45 * smoothstep(mouth_y + 18.0, mouth_y - 10.0, v[:, 1])))  # fmt: skip
    arch_z = back + 20.0
    for name, y0, y1, rx, rz in (
        ("teeth_upper", mouth_y - 7.0, mouth_y + 1.5, mw - 3.0, 21.0),
        ("teeth_lower", mouth_y + 0.5, mouth_y + 8.5, mw - 4.5, 19.5),
    ):
        v, f = _arch_strip(arch_z, rx, rz, y0, y1)
        reg = np.full(v.shape[0], Region.TEETH, np.uint8)
        gum_row = v[:, 1] == (y0 if name == "teeth_upper" else y1)
        reg[gum_row] = Region.GUM
        # darker towards the back of the arch (less light gets there)
        shade = 0.6 + 0.4 * smoothstep(arch_z - 6.0, arch_z - 19.0, v[:, 2])
        parts.append(Part(name, v, f, reg, shade))
    v, f = _ellipsoid(
        (0.0, mouth_y + 9.5, back + 13.0), (mw - 8.0, 5.5, 16.0), 8, 20, top_only=True
    )
    parts.append(Part("tongue", v, f, np.full(v.shape[0], Region.TONGUE, np.uint8)))
    return parts


def build_eyes(idn: Identity, centres: F64) -> tuple[list[Part], eyes.EyeballMesh]:
    ball = eyes.eyeball_mesh()
    parts = []
    for side, c in zip(("right", "left"), centres, strict=False):
        parts.append(Part(f"eyeball_{side}", ball.vertices + c, ball.faces.copy(),
                          ball.regions.copy(), ball.shade.copy()))  # fmt: skip
        rest = eyes.lid_state(np.zeros(52), side == "left", idn.eye_opening)
        for upper in (True, False):
            v = eyes.lid_vertices(rest, upper, side == "left") + c
            f = eyes.lid_faces(upper)
            tri = v[f]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            inward = np.einsum("ij,ij->i", n, tri.mean(axis=1) - c) < 0.0
            f[inward] = f[inward][:, ::-1]
            reg = np.zeros(v.shape[0], np.uint8)
            reg[: 2 * eyes.N_LID_ACROSS] = Region.EYELID_LINE if upper else Region.SKIN
            shade = np.ones(v.shape[0])
            if not upper:
                shade[: eyes.N_LID_ACROSS] = 0.8  # the lower lid's wet margin, a little darker
            parts.append(Part(f"lid_{'upper' if upper else 'lower'}_{side}", v, f, reg, shade))
    return parts, ball


def build_glasses(idn: Identity, centres: F64) -> list[Part]:
    """A frame: two rims (elliptic tubes) before the eyes, a bridge and two temples."""
    if not idn.glasses:
        return []
    verts, faces = [], []
    base = 0
    front_z = float(centres[:, 2].min()) - 24.0

    def tube(path: F64, radius: float, closed: bool) -> None:
        nonlocal base
        n = path.shape[0]
        tang = np.gradient(path, axis=0)
        if closed:
            tang = np.roll(path, -1, 0) - np.roll(path, 1, 0)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        ref = np.where(np.abs(tang[:, 1:2]) < 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
        b1 = np.cross(tang, ref)
        b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
        b2 = np.cross(tang, b1)
        ang = np.linspace(0.0, 2 * math.pi, 8, endpoint=False)
        ring = radius * (
            np.cos(ang)[None, :, None] * b1[:, None] + np.sin(ang)[None, :, None] * b2[:, None]
        )
        v = (path[:, None] + ring).reshape(-1, 3)
        m = n if closed else n - 1
        for i in range(m):
            for k in range(8):
                a = base + i * 8 + k
                b = base + i * 8 + (k + 1) % 8
                c = base + ((i + 1) % n) * 8 + k
                d = base + ((i + 1) % n) * 8 + (k + 1) % 8
                faces.extend([(a, c, b), (b, c, d)])
        verts.append(v)
        base += v.shape[0]

    t = np.linspace(0.0, 2 * math.pi, 36, endpoint=False)
    for c in centres:
        rim = np.stack(
            [c[0] + 21.0 * np.cos(t), c[1] + 2.0 + 15.0 * np.sin(t), np.full(t.size, front_z)], -1
        )
        tube(rim, 1.3, True)
    xb = abs(float(centres[0, 0])) - 21.0
    bridge = np.stack(
        [
            np.linspace(-xb, xb, 8),
            centres[0, 1] - 4.0 - 3.0 * np.sin(np.linspace(0, math.pi, 8)),
            np.full(8, front_z),
        ],
        -1,
    )
    tube(bridge, 1.1, False)
    for sx, c in zip((-1.0, 1.0), centres, strict=False):
        x0 = c[0] + sx * 21.0
        temple = np.stack(
            [
                np.linspace(x0, sx * 74.0, 10),
                np.full(10, c[1] - 2.0),
                np.linspace(front_z, 5.0, 10),
            ],
            -1,
        )
        tube(temple, 1.2, False)
    v = np.concatenate(verts)
    f = np.array(faces, np.int64)
    # (the renderer turns every normal towards the camera, so a thin tube needs no winding)
    return [Part("glasses", v, f, np.full(v.shape[0], Region.FRAME, np.uint8))]


# --------------------------------------------------------------------------- assembly


def build_face_mesh(idn: Identity) -> FaceMesh:
    skin, layout, centres, mw = build_skin(idn)
    mouth_y = EYE_Y + (MOUTH_Y - EYE_Y) * idn.length
    eye_parts, ball = build_eyes(idn, centres)
    parts = [
        skin,
        *eye_parts,
        *build_mouth(idn, skin, layout, mouth_y),
        *build_glasses(idn, centres),
    ]
    verts, faces, regions, shade, slices, albedo = [], [], [], [], {}, []
    pal = palette(idn)
    table = np.zeros((max(int(r) for r in Region) + 1, 3))
    for r, col in pal.items():
        table[int(r)] = col
    hair = np.asarray(pal[Region.BROW], float)
    base = 0
    for p in parts:
        n = p.vertices.shape[0]
        slices[p.name] = slice(base, base + n)
        verts.append(p.vertices)
        faces.append(p.faces + base)
        regions.append(p.regions)
        shade.append(p.shade)
        col = table[p.regions] * p.shade[:, None]
        # hair over skin: the skin's colour where the hair is sparse
        skin_col = table[Region.SKIN] * p.shade[:, None]
        hairy = (p.regions == Region.BROW) | (p.regions == Region.BEARD) | (p.hair_cover > 0)
        col[hairy] = (1.0 - p.hair_cover[hairy, None]) * skin_col[hairy] + p.hair_cover[
            hairy, None
        ] * hair
        albedo.append(col)
        base += n
    return FaceMesh(
        identity=idn, vertices=np.concatenate(verts), faces=np.concatenate(faces),
        regions=np.concatenate(regions), shade=np.concatenate(shade),
        albedo_bgr=np.concatenate(albedo), part_slices=slices,
        skin=layout, eye_centres=centres, mouth_corner_x=mw, mouth_y=mouth_y, eyeball_local=ball,
    )  # fmt: skip
