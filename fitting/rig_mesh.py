"""The generic head mesh: a procedural head of our own making, in the head frame, in mm.

Head frame: origin at the head's centre (between the ears); axes like the camera's when the
head looks straight into it: x right (image right = the subject's LEFT), y down, z forward
away from the camera, so the face points to -z.

The skin is the outermost root of an implicit field (smooth union of a cranium ellipsoid,
a lower-face superquadric and a neck cylinder, plus analytic bumps for brow ridge, eye
sockets, nose, cheeks, lips, chin, ears) along rays from the origin. Rays sit on a grid of
azimuth x elevation that is dense on the face (about 1.6 mm) and coarse at the back of the
head (about 13 mm). One grid row follows the lip groove; along it the upper and lower lip
have separate vertices (the lip seam), closed at the two mouth corners, and a mouth pocket
(inner lips, teeth, palate, back wall, floor) joins the two seam copies behind the lips, so
an open mouth shows a cavity and never a hole through the head.

Everything here is a pure function of the constants below: the build is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# ---- canonical feature design (head frame, mm) -------------------------------------------
EYE_X_MM = 31.5  # eye centres at +-31.5: 63 mm interpupillary distance
EYE_Y_MM = -20.0
EYE_HALF_WIDTH_MM = 15.0  # palpebral fissure 30 mm
EYE_UPPER_MM = 5.4  # upper lid above the eye's centre line at the middle
EYE_LOWER_MM = 4.6
EYE_TILT_MM = 0.8  # outer corner higher than the inner one (positive canthal tilt)
IRIS_RADIUS_MM = 5.9
PUPIL_RADIUS_MM = 2.4
GAZE_X_MM = 6.0  # iris travel at eyeLookIn/Out = 1
GAZE_Y_MM = 4.5  # iris travel at eyeLookUp/Down = 1

MOUTH_HALF_WIDTH_MM = 25.0
MOUTH_Y_MM = 52.0  # nominal height of the lip seam
MOUTH_Z_MM = -103.0

BROW_INNER_X_MM = 12.0
BROW_OUTER_X_MM = 54.0

JAW_HINGE_YZ_MM = (5.0, -10.0)  # the jaw's axis, parallel to x, in front of the ear canals
JAW_OPEN_DEG = 22.0

# ---- grid ---------------------------------------------------------------------------------
N_AZIMUTH = 128
N_ELEVATION = 84
ELEVATION_MIN_RAD = -1.25  # the neck is cut here, about 165 mm below the origin
ELEVATION_MAX_RAD = 1.53  # the last ring below the crown pole
SEAM_ELEVATION_RAD = -float(np.arctan2(MOUTH_Y_MM, -MOUTH_Z_MM))

# Mouth pocket profile: (dy down, dz back) in mm from the seam at the mouth's middle,
# from the upper seam copy round the cavity to the lower one; scaled down toward the corners.
POCKET_PROFILE_MM = np.array(
    [
        (0.0, 0.0), (-1.5, 2.5), (-2.5, 4.5),  # inner upper lip
        (5.0, 5.5), (5.0, 7.5), (-5.0, 10.0),  # upper incisors
        (-11.0, 16.0), (-13.0, 24.0), (-10.0, 32.0), (-3.0, 37.0),  # palate, back wall
        (4.0, 37.0), (10.0, 32.0), (13.0, 24.0), (11.0, 16.0),  # back wall, tongue
        (7.0, 12.5), (-1.0, 11.0), (-0.5, 9.0), (6.0, 8.0),  # lower incisors
        (6.0, 4.5), (3.0, 2.0), (0.0, 0.0),  # inner lower lip
    ]
)  # fmt: skip
# Control-point index ranges of the painted parts of the pocket (see POCKET_PROFILE_MM).
POCKET_UPPER_LIP = (0, 2)
POCKET_UPPER_TEETH = (2, 5)
POCKET_TONGUE = (11, 14)
POCKET_LOWER_TEETH = (14, 17)
POCKET_LOWER_LIP = (17, 20)
N_POCKET_ROWS = 30  # rows of the loop, both seam copies included


def smoothstep(edge0: float, edge1: float, v: np.ndarray) -> np.ndarray:
    """0 below edge0, 1 above edge1 (either order), C1 in between."""
    t = np.clip((v - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    m = np.minimum(a, b)
    return m - k * np.log(np.exp(-(a - m) / k) + np.exp(-(b - m) / k))


def _g(v: np.ndarray, c: float, s: float) -> np.ndarray:
    return np.exp(-0.5 * ((v - c) / s) ** 2)


def eye_lid_curves(x: np.ndarray, eye_x_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, top_y, bottom_y) of the neutral eye opening of the eye centred at ``eye_x_mm``.

    ``u`` is -1..1 across the opening (outside that, the curves are clamped to the corner).
    """
    u = (x - eye_x_mm) / EYE_HALF_WIDTH_MM
    uc = np.clip(u, -1.0, 1.0)
    u_out = uc * np.sign(eye_x_mm)  # +1 at the outer (lateral) corner
    s = 1.0 - uc * uc
    centre = EYE_Y_MM - EYE_TILT_MM * u_out
    top = centre - EYE_UPPER_MM * s**0.6
    bottom = centre + EYE_LOWER_MM * s**0.75
    return u, top, bottom


def brow_curve(ax: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre_y, thickness) of the neutral brow at |x| = ``ax`` (mm)."""
    f = np.clip((ax - BROW_INNER_X_MM) / (BROW_OUTER_X_MM - BROW_INNER_X_MM), 0.0, 1.0)
    centre = -35.5 - 6.0 * np.exp(-(((ax - 34.0) / 14.0) ** 2))
    thickness = 7.0 - 4.0 * f
    return centre, thickness


def lip_heights(x: np.ndarray, half_width_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Heights of the upper (with a cupid's bow) and lower red lip above/below the seam."""
    s = np.clip(1.0 - (x / half_width_mm) ** 2, 0.0, 1.0)
    ax = np.abs(x)
    upper = (
        8.0 + 1.5 * np.exp(-(((ax - 6.0) / 4.0) ** 2)) - 1.2 * np.exp(-((x / 2.5) ** 2))
    ) * s**0.55
    lower = 10.0 * s**0.6
    return upper, lower


def head_field(p: np.ndarray) -> np.ndarray:
    """Implicit head: negative inside, about a signed distance in mm near the skin."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    ax = np.abs(x)
    # Cranium: a superquadric, squarer than an ellipsoid so the crown is not an egg's tip.
    qh_cr = (np.abs(x / 76.0) ** 2.2 + np.abs((z - 2.0) / 97.0) ** 2.2) ** (2.8 / 2.2)
    cranium = ((qh_cr + np.abs((y + 30.0) / 105.0) ** 2.8) ** (1.0 / 2.8) - 1.0) * 90.0
    rx = 63.0 - 16.0 * smoothstep(30.0, 100.0, y)
    qh = (np.abs(x / rx) ** 2.4 + np.abs((z + 35.0) / 62.0) ** 2.4) ** (4.0 / 2.4)
    lower_face = ((qh + np.abs((y - 25.0) / 72.0) ** 4) ** 0.25 - 1.0) * 60.0
    neck = np.maximum((np.sqrt((x / 50.0) ** 2 + ((z - 12.0) / 54.0) ** 2) - 1.0) * 52.0, 30.0 - y)
    f = _smin(_smin(cranium, lower_face, 14.0), neck, 12.0)
    # Ears: flat blobs on the sides.
    f = f - 9.0 * np.exp(
        -0.5 * (((ax - 74.0) / 6.0) ** 2 + ((y - 8.0) / 17.0) ** 2 + ((z - 8.0) / 10.0) ** 2)
    )
    return f - smoothstep(-45.0, -75.0, z) * face_relief(x, y, z)


def face_relief(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Outward relief of the face (mm) over the base shape, as a function of the frontal x, y."""
    ax = np.abs(x)
    # Nose: bridge 6 mm at the eyes, tip 21 mm, a steep underside to the subnasale at y 32.
    yt = np.clip((y + 22.0) / 44.0, 0.0, 1.0)
    ridge = np.where(
        y < -22.0,
        6.0 * _g(y, -22.0, 8.0),
        np.where(
            y <= 22.0,
            6.0 + 15.0 * yt**1.6,
            21.0 * np.clip(1.0 - ((y - 22.0) / 10.5) ** 2, 0.0, 1.0) ** 0.7,
        ),
    )
    half_w = 7.5 + 8.0 * smoothstep(-8.0, 24.0, y)
    nose = ridge * np.clip(1.0 - (ax / half_w) ** 2, 0.0, 1.0) ** 0.9
    alae = 7.0 * np.exp(-0.5 * (((ax - 13.0) / 4.5) ** 2 + ((y - 26.0) / 4.5) ** 2))
    sockets = -9.0 * np.exp(-0.5 * (((ax - 32.0) / 14.0) ** 2 + ((y + 18.0) / 10.0) ** 2))
    eyeballs = 5.0 * np.exp(-0.5 * (((ax - EYE_X_MM) ** 2 + (y - EYE_Y_MM) ** 2) / 8.0**2))
    brow_ridge = 5.0 * _g(y, -38.0, 7.0) * smoothstep(62.0, 45.0, ax)
    cheeks = 7.0 * np.exp(-0.5 * (((ax - 40.0) / 16.0) ** 2 + ((y - 8.0) / 12.0) ** 2))
    lip_win = smoothstep(MOUTH_HALF_WIDTH_MM + 5.0, MOUTH_HALF_WIDTH_MM - 7.0, ax)
    upper_lip = 4.5 * _g(y, MOUTH_Y_MM - 6.5, 4.5) * lip_win
    lower_lip = (
        4.0
        * _g(y, MOUTH_Y_MM + 6.5, 4.5)
        * smoothstep(MOUTH_HALF_WIDTH_MM + 3.0, MOUTH_HALF_WIDTH_MM - 9.0, ax)
    )
    # The lip groove follows the seam's grid row (constant elevation from the origin).
    elev = np.arctan2(-y, np.sqrt(x * x + z * z))
    groove = (
        -2.0
        * _g(elev * 105.0, SEAM_ELEVATION_RAD * 105.0, 1.3)
        * smoothstep(MOUTH_HALF_WIDTH_MM + 4.0, MOUTH_HALF_WIDTH_MM - 2.0, ax)
    )
    sulcus = -2.5 * _g(y, 71.0, 3.5) * smoothstep(30.0, 10.0, ax)
    chin = 6.0 * np.exp(-0.5 * ((x / 15.0) ** 2 + ((y - 84.0) / 9.0) ** 2))
    return (
        nose
        + alae
        + sockets
        + eyeballs
        + brow_ridge
        + cheeks
        + upper_lip
        + lower_lip
        + groove
        + sulcus
        + chin
    )


def _warp(
    s: np.ndarray, peak: float, width: float, centre: float, lo: float, hi: float
) -> np.ndarray:
    """Map uniform s in [0, 1] to [lo, hi] with sample density 1 + peak * gaussian."""
    fine = np.linspace(lo, hi, 20001)
    rho = 1.0 + peak * _g(fine, centre, width)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (rho[1:] + rho[:-1]) * np.diff(fine))])
    return np.interp(s * cdf[-1], cdf, fine)


@dataclass(frozen=True)
class MeshBuild:
    """The generic mesh and the per-vertex tables the shapes and the paint need."""

    vertices: np.ndarray  # (V,3) float64
    faces: np.ndarray  # (F,3) int32
    is_pocket: np.ndarray  # (V,) bool
    pocket_t: np.ndarray  # (V,) loop parameter 0..1 for pocket vertices, -1 elsewhere
    pocket_index: (
        np.ndarray
    )  # (V,) control-point position (float) along POCKET_PROFILE_MM, -1 elsewhere
    upper: np.ndarray  # (V,) float 0..1: 1 on the upper-lip side of the mouth, 0 on the lower
    seam_upper: np.ndarray  # (M,) vertex ids of the upper seam copies, corners included, by x
    seam_lower: np.ndarray  # (M,) the matching lower copies (corners shared)
    seam_of: np.ndarray  # (V,) index into seam_* of the vertex's mouth column, -1 outside
    pocket_scale: np.ndarray  # (V,) the loop's scale at the vertex's column (pocket), 0 elsewhere
    seam_mm: np.ndarray  # (M,3) seam positions, by x


def _ray_radius(dirs: np.ndarray) -> np.ndarray:
    """Outermost root of head_field along rays from the origin (3 mm scan, then bisection)."""
    step_mm = 3.0  # thinner than every feature along a ray (the ears are the thinnest, ~8 mm)
    t = np.arange(40.0, 262.0, step_mm)
    f = head_field(dirs[:, None, :] * t[None, :, None])
    inside = f < 0.0
    last = inside.shape[1] - 1 - np.argmax(inside[:, ::-1], axis=1)
    lo = t[last]
    hi = lo + step_mm
    for _ in range(13):
        mid = 0.5 * (lo + hi)
        fm = head_field(dirs * mid[:, None])
        lo = np.where(fm < 0.0, mid, lo)
        hi = np.where(fm < 0.0, hi, mid)
    return 0.5 * (lo + hi)


def _snap_lid_rows(verts: np.ndarray, az: np.ndarray, el: np.ndarray, grid: np.ndarray) -> None:
    """Move the grid vertex nearest each lid margin (per eye column) onto the margin.

    The lid curves cross the grid's rows at arbitrary heights; with a vertex on the margin a
    blink folds the lid exactly at its edge, and the eyelid landmarks lie on the lids. Each
    such vertex slides along its own column (elevation), between its neighbours, so the grid
    stays a grid.
    """
    jobs = []  # (vertex id, azimuth, elevation toward the margin, own elevation, eye x, upper?)
    for ex in (-EYE_X_MM, EYE_X_MM):
        for j in range(grid.shape[1]):
            col = grid[:, j]
            v = verts[col]
            near = (v[:, 2] < -60.0) & (np.abs(v[:, 1] - EYE_Y_MM) < 12.0)
            if not near.any():
                continue
            u, top, bot = eye_lid_curves(np.array([v[near, 0].mean()]), ex)
            if abs(u[0]) >= 0.97:
                continue
            for target, upper in ((top[0], True), (bot[0], False)):
                side = (v[:, 1] < target) if upper else (v[:, 1] > target)
                cand = np.nonzero(near & side & (np.abs(v[:, 1] - target) < 3.0))[0]
                if cand.size == 0:
                    continue
                k = int(cand[np.argmin(np.abs(v[cand, 1] - target))])
                k_other = k - 1 if upper else k + 1  # the neighbour across the margin
                e_far = el[k] + 0.9 * (el[k_other] - el[k])
                jobs.append((col[k], az[j], e_far, el[k], ex, upper))
    if not jobs:
        return
    ids = np.array([jb[0] for jb in jobs])
    a = np.array([jb[1] for jb in jobs])
    lo = np.array([jb[3] for jb in jobs])  # on the vertex's own side of the margin
    hi = np.array([jb[2] for jb in jobs])  # across it
    ex = np.array([jb[4] for jb in jobs])
    upper = np.array([jb[5] for jb in jobs])

    def side_of(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = _directions(a, e)
        p = d * _ray_radius(d)[:, None]
        _, top, bot = eye_lid_curves(p[:, 0], ex)
        # keep 0.05 mm on the vertex's own side
        own = np.where(upper, p[:, 1] < top - 0.05, p[:, 1] > bot + 0.05)
        return own, p

    own_far, _ = side_of(hi)
    ok = ~own_far  # the margin lies between the vertex and 90% of the way to its neighbour
    for _ in range(16):
        mid = 0.5 * (lo + hi)
        own, _ = side_of(mid)
        lo = np.where(own, mid, lo)
        hi = np.where(own, hi, mid)
    _, p = side_of(lo)
    verts[ids[ok]] = p[ok]


def _directions(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(el) * np.sin(az), -np.sin(el), -np.cos(el) * np.cos(az)], axis=-1)


def _resample_profile(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (n,2), t (n,), control-point position (n,)) evenly along the pocket loop."""
    prof = POCKET_PROFILE_MM
    seg = np.linalg.norm(np.diff(prof, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], n)
    pts = np.stack([np.interp(s, cum, prof[:, 0]), np.interp(s, cum, prof[:, 1])], axis=1)
    return pts, s / cum[-1], np.interp(s, cum, np.arange(len(prof), dtype=float))


def build_mesh() -> MeshBuild:
    """Build the generic head mesh (about 11k vertices, 21k triangles); deterministic."""
    half = N_AZIMUTH // 2
    s_az = np.arange(-half, half) / half  # -1 .. 1 (exclusive), symmetric about 0
    az_half = _warp(np.abs(s_az), 7.0, 0.6, 0.0, 0.0, np.pi)
    az = np.sign(s_az) * az_half
    el = _warp(
        np.linspace(0.0, 1.0, N_ELEVATION), 6.0, 0.4, -0.12, ELEVATION_MIN_RAD, ELEVATION_MAX_RAD
    )
    k_seam = int(np.argmin(np.abs(el - SEAM_ELEVATION_RAD)))
    el[k_seam] = SEAM_ELEVATION_RAD
    azg, elg = np.meshgrid(az, el)  # (rows, cols): row k = elevation, col j = azimuth
    dirs = _directions(azg.ravel(), elg.ravel())
    pole = _directions(np.array([0.0]), np.array([np.pi / 2]))
    all_dirs = np.concatenate([dirs, pole])
    verts = all_dirs * _ray_radius(all_dirs)[:, None]
    n_rows, n_cols = el.size, az.size
    grid = np.arange(n_rows * n_cols).reshape(n_rows, n_cols)
    pole_id = n_rows * n_cols
    _snap_lid_rows(verts, az, el, grid)

    # Lip seam: seam-row columns strictly between the corners get a lower copy.
    seam_row = grid[k_seam]
    seam_x = verts[seam_row, 0]
    mouth_cols = np.nonzero((np.abs(seam_x) < MOUTH_HALF_WIDTH_MM) & (verts[seam_row, 2] < 0.0))[0]
    j_right, j_left = mouth_cols[0] - 1, mouth_cols[-1] + 1  # corner columns (shared)
    n_base = verts.shape[0]
    lower_copy = {int(j): n_base + i for i, j in enumerate(mouth_cols)}
    verts = np.concatenate([verts, verts[seam_row[mouth_cols]]])

    faces = []
    for k in range(n_rows - 1):
        for j in range(n_cols):
            j1 = (j + 1) % n_cols
            a, b, c, d = grid[k, j], grid[k, j1], grid[k + 1, j1], grid[k + 1, j]
            if k + 1 == k_seam:  # quads just below the seam use the lower copies
                c = lower_copy.get(j1, c)
                d = lower_copy.get(j, d)
            faces.append((a, b, c))
            faces.append((a, c, d))
    for j in range(n_cols):
        faces.append((grid[-1, j], grid[-1, (j + 1) % n_cols], pole_id))

    # Mouth pocket: one loop per mouth column from the upper copy to the lower copy.
    seam_cols = np.arange(j_right, j_left + 1)
    seam_upper = seam_row[seam_cols]
    seam_lower = np.array([lower_copy.get(int(j), seam_row[j]) for j in seam_cols])
    seam_mm = verts[seam_upper].copy()
    corner_half = 0.5 * (abs(seam_mm[0, 0]) + abs(seam_mm[-1, 0]))
    scale_cols = np.sqrt(np.clip(1.0 - (seam_mm[:, 0] / corner_half) ** 2, 0.0, 1.0))
    prof_pts, prof_t, prof_idx = _resample_profile(N_POCKET_ROWS)
    n_inner = N_POCKET_ROWS - 2
    loop_ids = np.zeros((seam_cols.size, N_POCKET_ROWS), dtype=np.int64)
    new_pts = []
    next_id = verts.shape[0]
    pocket_t_list, pocket_idx_list, pocket_scale_list, pocket_col_list = [], [], [], []
    for ci in range(seam_cols.size):
        loop_ids[ci, 0] = seam_upper[ci]
        loop_ids[ci, -1] = seam_lower[ci]
        if ci in (0, seam_cols.size - 1):
            loop_ids[ci, 1:-1] = seam_upper[ci]
            continue
        base = seam_mm[ci]
        sc = scale_cols[ci]
        pts = base + sc * np.stack(
            [np.zeros(n_inner), prof_pts[1:-1, 0], prof_pts[1:-1, 1]], axis=1
        )
        new_pts.append(pts)
        loop_ids[ci, 1:-1] = np.arange(next_id, next_id + n_inner)
        next_id += n_inner
        pocket_t_list.append(prof_t[1:-1])
        pocket_idx_list.append(prof_idx[1:-1])
        pocket_scale_list.append(np.full(n_inner, sc))
        pocket_col_list.append(np.full(n_inner, ci))
    verts = np.concatenate([verts, *new_pts])
    pocket_faces = []
    for ci in range(seam_cols.size - 1):
        for r in range(N_POCKET_ROWS - 1):
            a, b = loop_ids[ci, r], loop_ids[ci + 1, r]
            c, d = loop_ids[ci + 1, r + 1], loop_ids[ci, r + 1]
            for tri in ((a, b, c), (a, c, d)):
                if len(set(tri)) == 3:
                    pocket_faces.append(tri)
    faces_arr = np.array(faces, dtype=np.int64)
    pocket_arr = np.array(pocket_faces, dtype=np.int64)

    # Orientation: skin normals point away from the head's centre, pocket normals into the cavity.
    faces_arr = _orient(verts, faces_arr, lambda cen: cen - np.array([0.0, 20.0, 0.0]))
    cavity = seam_mm[len(seam_mm) // 2] + np.array([0.0, 0.0, 20.0])
    pocket_arr = _orient(verts, pocket_arr, lambda cen: cavity - cen)
    all_faces = np.concatenate([faces_arr, pocket_arr]).astype(np.int32)

    n_v = verts.shape[0]
    is_pocket = np.zeros(n_v, dtype=bool)
    is_pocket[n_base + mouth_cols.size :] = True
    pocket_t = np.full(n_v, -1.0)
    pocket_index = np.full(n_v, -1.0)
    pocket_scale = np.zeros(n_v)
    seam_of = np.full(n_v, -1, dtype=np.int64)
    if pocket_t_list:
        pocket_t[is_pocket] = np.concatenate(pocket_t_list)
        pocket_index[is_pocket] = np.concatenate(pocket_idx_list)
        pocket_scale[is_pocket] = np.concatenate(pocket_scale_list)
        seam_of[is_pocket] = np.concatenate(pocket_col_list)
    # Mouth columns of the skin grid: every grid vertex in those columns, and the copies.
    for ci, j in enumerate(seam_cols):
        seam_of[grid[:, j]] = ci
        seam_of[seam_lower[ci]] = ci
    # Upper/lower side: hard inside the mouth, smooth outside the corners.
    upper = 1.0 / (1.0 + np.exp((verts[:, 1] - MOUTH_Y_MM) / 3.0))
    rows = np.repeat(np.arange(n_rows), n_cols)
    in_mouth_col = np.zeros(n_base, dtype=bool)
    in_mouth_col[grid[:, mouth_cols].ravel()] = True
    base_ids = np.arange(n_rows * n_cols)
    hard = base_ids[in_mouth_col[: n_rows * n_cols]]
    upper[hard] = (rows[hard] >= k_seam).astype(float)
    upper[n_base : n_base + mouth_cols.size] = 0.0
    upper[is_pocket] = 1.0 - smoothstep(0.42, 0.58, pocket_t[is_pocket])
    return MeshBuild(
        vertices=verts,
        faces=all_faces,
        is_pocket=is_pocket,
        pocket_t=pocket_t,
        pocket_index=pocket_index,
        upper=upper,
        seam_upper=seam_upper.astype(np.int64),
        seam_lower=seam_lower.astype(np.int64),
        seam_of=seam_of,
        pocket_scale=pocket_scale,
        seam_mm=seam_mm,
    )


def _orient(verts: np.ndarray, faces: np.ndarray, outward) -> np.ndarray:
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    # The grid's winding is consistent by construction: one global decision, by area vote.
    votes = np.einsum("ij,ij->i", n, outward(tri.mean(axis=1)))
    return (
        faces[:, [0, 2, 1]] if np.sum(np.sign(votes) * np.linalg.norm(n, axis=1)) < 0.0 else faces
    )
