"""Pictures of what the simulator renders: RGB, colour-mapped depth, truth landmarks.

``avrig sim snapshot`` calls :func:`snapshot`; the docs' snapshot grid comes from it too.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt

from sim.config import SimConfig
from sim.devices import SimWorld

U8 = npt.NDArray[np.uint8]


def colorize_depth(
    depth_mm: npt.NDArray[np.uint16], near_mm: float = 400.0, far_mm: float = 900.0
) -> U8:
    """Depth as a colour image (near = red, far = blue, no measurement = black)."""
    import cv2

    d = depth_mm.astype(np.float32)
    scaled = np.clip((far_mm - d) / (far_mm - near_mm), 0.0, 1.0)
    img = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_JET)
    img[depth_mm == 0] = 0
    return img


def draw_landmarks(bgr: U8, landmarks_2d: npt.NDArray[np.floating]) -> U8:
    """The 68 truth landmarks drawn over a copy of the frame (sub-pixel accurate circles)."""
    import cv2

    out = bgr.copy()
    shift = 4
    for u, v in np.asarray(landmarks_2d, dtype=np.float64):
        if np.isfinite(u) and np.isfinite(v):
            centre = (round(u * (1 << shift)), round(v * (1 << shift)))
            cv2.circle(out, centre, 2 << shift, (0, 255, 0), -1, cv2.LINE_AA, shift)
    return out


def snapshot(
    cfg: SimConfig,
    frames: int,
    out_dir: str | Path,
    *,
    cache_dir: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[Path]:
    """Render ``frames`` colour frames spread evenly over the performance and write, for each,
    ``NNNN_rgb.png``, ``NNNN_depth.png`` and ``NNNN_landmarks.png``, plus ``grid.png`` with
    them side by side. Returns the paths written."""
    import cv2

    if frames < 1:
        raise ValueError("frames must be at least 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    world = SimWorld(cfg, cache_dir=cache_dir, progress=progress)
    truth = world.truth()
    renderer = world.make_renderer()
    n = len(truth["rgb_seq"])
    picks = np.unique(np.linspace(0, n - 1, frames).round().astype(int))
    written: list[Path] = []
    rows = []
    for i, k in enumerate(picks):
        if progress:
            progress(f"rendering frame {i + 1}/{len(picks)}")
        t_s = float(world.perf_time_s(truth["rgb_t_true_ns"][k]))
        rng = np.random.default_rng([cfg.seed, 7, int(k)])
        result = renderer.render(
            truth["blendshapes"][k], truth["head_pose"][k], t_s, rng, with_depth=True
        )
        rgb = np.ascontiguousarray(result.bgr)
        depth = colorize_depth(result.depth_mm)
        marks = draw_landmarks(rgb, truth["landmarks_2d"][k])
        for name, img in (("rgb", rgb), ("depth", depth), ("landmarks", marks)):
            path = out / f"{int(k):05d}_{name}.png"
            cv2.imwrite(str(path), img)
            written.append(path)
        rows.append(np.hstack([rgb, depth, marks]))
    grid = out / "grid.png"
    cv2.imwrite(str(grid), np.vstack(rows))
    written.append(grid)
    return written
