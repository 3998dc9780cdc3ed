"""Time the generic rig (build, shape, paint) and write an expression preview PNG.

    python bench/bench_rig.py                       # figures
    python bench/bench_rig.py --preview out.png     # plus a sheet of expressions
    python bench/bench_rig.py --preview out.png --seed 3   # a synthetic subject's rig
    python bench/bench_rig.py --subjects subjects.png      # subjects 0-5 side by side
    python bench/bench_rig.py --mediapipe --seed 3          # what MediaPipe reads off the renders

The preview is an orthographic raycast (open3d) of the posed mesh, coloured by ``paint`` at
the hits' neutral coordinates and shaded by a frontal key light: what a renderer does, without
the camera model.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

EXPRESSIONS: tuple[tuple[str, dict[str, float]], ...] = (
    ("neutral", {}),
    ("jawOpen", {"jawOpen": 0.6}),
    (
        "smile",
        {
            "mouthSmileLeft": 1.0,
            "mouthSmileRight": 1.0,
            "cheekSquintLeft": 0.5,
            "cheekSquintRight": 0.5,
        },
    ),
    ("blink L", {"eyeBlinkLeft": 1.0}),
    ("look left", {"eyeLookOutLeft": 1.0, "eyeLookInRight": 1.0}),
    (
        "brows up",
        {
            "browInnerUp": 1.0,
            "browOuterUpLeft": 1.0,
            "browOuterUpRight": 1.0,
            "eyeWideLeft": 0.6,
            "eyeWideRight": 0.6,
        },
    ),
    ("pucker", {"mouthPucker": 1.0}),
    ("funnel+jaw", {"mouthFunnel": 1.0, "jawOpen": 0.3}),
    ("tongueOut", {"jawOpen": 0.5, "tongueOut": 1.0}),
    (
        "frown+browDown",
        {"mouthFrownLeft": 1.0, "mouthFrownRight": 1.0, "browDownLeft": 1.0, "browDownRight": 1.0},
    ),
    ("jawOpen+close", {"jawOpen": 0.5, "mouthClose": 0.5}),
    (
        "sneer+squint",
        {"noseSneerLeft": 1.0, "noseSneerRight": 1.0, "eyeSquintLeft": 1.0, "eyeSquintRight": 1.0},
    ),
    ("cheekPuff", {"cheekPuff": 1.0}),
    ("jawLeft+mouthLeft", {"jawLeft": 1.0, "mouthLeft": 1.0, "jawOpen": 0.15}),
)

DEFAULT_PALETTE = {
    0: (150, 175, 215),  # SKIN (BGR)
    1: (95, 95, 175),  # LIPS
    2: (235, 240, 240),  # SCLERA
    3: (70, 90, 60),  # IRIS
    4: (15, 15, 15),  # PUPIL
    5: (40, 55, 70),  # BROW
    6: (30, 25, 45),  # MOUTH_INTERIOR
    7: (225, 235, 240),  # TEETH
    8: (110, 110, 200),  # TONGUE
    9: (50, 60, 90),  # NOSTRIL
    10: (30, 30, 40),  # EYELID_LINE
}


def weights_of(expr: dict[str, float]) -> np.ndarray:
    from fitting.arkit import INDEX, N_BLENDSHAPES

    w = np.zeros(N_BLENDSHAPES)
    for k, val in expr.items():
        w[INDEX[k]] = val
    return w


def render_ortho(
    rig, weights: np.ndarray, palette: dict, size_px: int = 320, yaw_deg: float = 0.0
) -> np.ndarray:
    """BGR image of the rig at ``weights``, orthographic from -z, 0.9 mm per pixel at 320 px."""
    import open3d as o3d

    verts = rig.shape(weights)
    a = np.radians(yaw_deg)
    rot = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    posed = verts @ rot.T
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(posed.astype(np.float32), np.asarray(rig.faces, dtype=np.uint32))
    mm_per_px = 290.0 / size_px
    ii, jj = np.mgrid[0:size_px, 0:size_px]
    xs = (jj - size_px / 2) * mm_per_px
    ys = (ii - size_px / 2) * mm_per_px + 10.0
    rays = np.zeros((size_px * size_px, 6), dtype=np.float32)
    rays[:, 0] = xs.ravel()
    rays[:, 1] = ys.ravel()
    rays[:, 2] = -400.0
    rays[:, 5] = 1.0
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    uv = hit["primitive_uvs"].numpy()
    ok = prim != np.iinfo(np.uint32).max
    img = np.full((size_px * size_px, 3), 60, dtype=np.float64)
    tri = np.asarray(rig.faces)[prim[ok]]
    u, v = uv[ok, 0], uv[ok, 1]
    bary = np.stack([1.0 - u - v, u, v], axis=1)
    neutral = np.einsum("nk,nkj->nj", bary, rig.neutral_mm[tri])
    labels = rig.paint(neutral, weights)
    tp = posed[tri]
    n = np.cross(tp[:, 1] - tp[:, 0], tp[:, 2] - tp[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    light = np.array([0.3, -0.4, -0.87])
    shade = 0.3 + 0.7 * np.clip(np.abs(n @ light), 0.0, 1.0)
    lut = np.array(
        [palette.get(k, (255, 0, 255)) for k in range(max(palette) + 1)], dtype=np.float64
    )
    img[ok] = lut[labels] * shade[:, None]
    return np.clip(img, 0, 255).astype(np.uint8).reshape(size_px, size_px, 3)


def preview_sheet(rig, palette: dict, path: str, size_px: int = 256) -> None:
    import cv2

    tiles = []
    for name, expr in EXPRESSIONS:
        im = render_ortho(rig, weights_of(expr), palette, size_px=size_px)
        cv2.putText(
            im, name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
        )
        tiles.append(im)
    side = render_ortho(rig, weights_of({}), palette, size_px=size_px, yaw_deg=60.0)
    cv2.putText(
        side, "yaw 60", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
    )
    tiles.append(side)
    while len(tiles) % 5:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i : i + 5], axis=1) for i in range(0, len(tiles), 5)]
    cv2.imwrite(path, np.concatenate(rows, axis=0), [cv2.IMWRITE_PNG_COMPRESSION, 9])


def mediapipe_check(seed: int) -> None:
    """An independent reading of the rig: MediaPipe's FaceLandmarker on sim.render frames."""
    from pathlib import Path

    from fitting.arkit import BLENDSHAPE_NAMES
    from fitting.landmarks import MediaPipeLandmarks
    from sim.render import RenderConfig, Renderer, oak_d_calibration
    from tests.rig_subjects import make_rig_subject as make_subject

    model = (
        Path(__file__).resolve().parent.parent.parent / "shared" / "models" / "face_landmarker.task"
    )
    subj = make_subject(seed)
    renderer = Renderer(oak_d_calibration(), subj.rig, subj.palette, RenderConfig())
    pose = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 550.0])
    base = None
    with MediaPipeLandmarks(model, video=False) as mp:
        for i, (name, expr) in enumerate((("neutral", {}), *MEDIAPIPE_EXPRESSIONS)):
            res = renderer.render(
                weights_of(expr), pose, 0.5, np.random.default_rng(i), with_depth=False
            )
            lm = mp.detect(res.bgr, i * 33)
            if lm is None:
                print(f"{name:12s} face NOT found")
                continue
            err = np.linalg.norm(lm.points_px - res.landmarks_2d, axis=1)
            scores = np.asarray(lm.blendshapes)
            base = scores if base is None else base
            d = scores - base
            top = ", ".join(f"{BLENDSHAPE_NAMES[j]} {d[j]:+.2f}" for j in np.argsort(-d)[:3])
            print(
                f"{name:12s} landmark error median {np.median(err[17:]):.1f} px "
                f"(jaw line {np.median(err[:17]):.1f} px) | strongest rises: {top}"
            )


MEDIAPIPE_EXPRESSIONS: tuple[tuple[str, dict[str, float]], ...] = (
    ("jawOpen", {"jawOpen": 0.7}),
    ("blinkLeft", {"eyeBlinkLeft": 1.0}),
    ("smile", {"mouthSmileLeft": 1.0, "mouthSmileRight": 1.0}),
    ("pucker", {"mouthPucker": 1.0}),
    ("browsUp", {"browInnerUp": 1.0, "browOuterUpLeft": 1.0, "browOuterUpRight": 1.0}),
    ("lookLeft", {"eyeLookOutLeft": 1.0, "eyeLookInRight": 1.0}),
    ("squint", {"eyeSquintLeft": 1.0, "eyeSquintRight": 1.0}),
    ("wide", {"eyeWideLeft": 1.0, "eyeWideRight": 1.0}),
    ("stretch", {"mouthStretchLeft": 1.0, "mouthStretchRight": 1.0}),
    ("browDown", {"browDownLeft": 1.0, "browDownRight": 1.0}),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preview", help="write a PNG sheet of expressions here")
    ap.add_argument("--seed", type=int, default=None, help="preview a synthetic subject instead")
    ap.add_argument("--subjects", help="write a PNG row of subjects 0-5 (neutral, smile) here")
    ap.add_argument(
        "--mediapipe",
        action="store_true",
        help="render expressions with sim.render and print MediaPipe's landmark error and "
        "its strongest blendshape responses (needs mediapipe and ../shared/models)",
    )
    args = ap.parse_args()

    from fitting import rig as rig_mod

    t0 = time.perf_counter()
    rig = rig_mod.generic_rig()
    t_build = time.perf_counter() - t0
    print(f"generic_rig build: {t_build:.2f} s; V={rig.neutral_mm.shape[0]} F={rig.faces.shape[0]}")
    rng = np.random.default_rng(0)
    w = rng.uniform(0.0, 1.0, 52) * (rng.uniform(size=52) < 0.3)
    t0 = time.perf_counter()
    for _ in range(50):
        v = rig.shape(w)
    print(f"shape(): {(time.perf_counter() - t0) / 50 * 1e3:.2f} ms")
    pts = v[rng.integers(0, v.shape[0], 40000)]
    pts = rig.neutral_mm[rng.integers(0, v.shape[0], 40000)]
    t0 = time.perf_counter()
    for _ in range(10):
        rig.paint(pts, w)
    print(f"paint() 40k points: {(time.perf_counter() - t0) / 10 * 1e3:.1f} ms")
    palette = DEFAULT_PALETTE
    if args.seed is not None:
        from tests.rig_subjects import make_rig_subject as make_subject

        t0 = time.perf_counter()
        subj = make_subject(args.seed)
        print(f"make_subject({args.seed}): {time.perf_counter() - t0:.2f} s")
        rig = subj.rig
        palette = {int(k): v for k, v in subj.palette.items()}
        t0 = time.perf_counter()
        rig.paint(pts[:10], w)
        print(
            f"subject paint() first call (builds the warp's inverse table): {time.perf_counter() - t0:.2f} s"
        )
        t0 = time.perf_counter()
        for _ in range(10):
            rig.paint(pts, w)
        print(f"subject paint() 40k points: {(time.perf_counter() - t0) / 10 * 1e3:.1f} ms")
    if args.preview:
        preview_sheet(rig, palette, args.preview)
        print(f"wrote {args.preview}")
    if args.mediapipe:
        mediapipe_check(3 if args.seed is None else args.seed)
    if args.subjects:
        import cv2

        from tests.rig_subjects import make_rig_subject as make_subject

        rows = []
        for expr in ({}, {"mouthSmileLeft": 0.8, "mouthSmileRight": 0.8, "jawOpen": 0.15}):
            tiles = []
            for seed in range(6):
                subj = make_subject(seed)
                pal = {int(k): v for k, v in subj.palette.items()}
                tiles.append(
                    render_ortho(subj.rig, weights_of(expr), pal, size_px=260)[10:250, 30:230]
                )
            rows.append(np.concatenate(tiles, axis=1))
        cv2.imwrite(args.subjects, np.concatenate(rows, axis=0), [cv2.IMWRITE_PNG_COMPRESSION, 9])
        print(f"wrote {args.subjects}")


if __name__ == "__main__":
    main()
