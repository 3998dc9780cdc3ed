"""Face tracker: follows a moving face, holds still on a still one, frames chin and brows,
reports a lost face, and crops sub-pixel; on a drawn face and on a rendered sim face."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.errors import ConfigError
from inference.face_track import (
    CROP_PX,
    FaceTrackConfig,
    FaceTracker,
    crop_box,
    jitter_box,
    square_box,
)

H, W = 400, 640
FRAME_NS = 16_666_667


def draw_face(img: np.ndarray, cx: int, cy: int, s: int) -> None:
    """A face-like pattern Haar's cascade finds: skin oval, eyes with pupils, brows, nose,
    lips. ``s`` is half the oval's height (chin at cy + s, crown at cy - s)."""
    cv2.ellipse(img, (cx, cy), (int(0.75 * s), s), 0, 0, 360, (150, 175, 205), -1)
    for side in (-1, 1):
        ex, ey = cx + int(side * 0.33 * s), cy - int(0.2 * s)
        cv2.ellipse(img, (ex, ey), (int(0.17 * s), int(0.08 * s)), 0, 0, 360, (235, 235, 235), -1)
        cv2.circle(img, (ex, ey), int(0.07 * s), (40, 30, 30), -1)
        cv2.ellipse(img, (ex, ey - int(0.16 * s)), (int(0.2 * s), int(0.05 * s)), 0, 0, 360, (40, 50, 60), -1)  # fmt: skip
    cv2.ellipse(img, (cx, cy + int(0.15 * s)), (int(0.08 * s), int(0.14 * s)), 0, 0, 360, (120, 140, 175), -1)  # fmt: skip
    cv2.ellipse(img, (cx, cy + int(0.5 * s)), (int(0.28 * s), int(0.08 * s)), 0, 0, 360, (70, 60, 150), -1)  # fmt: skip


@pytest.fixture(scope="module")
def background() -> np.ndarray:
    rng = np.random.default_rng(1)
    bg = rng.normal(100, 20, (H, W, 3)).clip(0, 255).astype(np.uint8)
    return cv2.GaussianBlur(bg, (0, 0), 3)


@pytest.fixture(scope="module")
def face_image(background: np.ndarray) -> np.ndarray:
    img = background.copy()
    draw_face(img, 320, 200, 100)
    return cv2.GaussianBlur(img, (5, 5), 1.2)


def shifted(img: np.ndarray, dx: float, dy: float, rng: np.random.Generator) -> np.ndarray:
    """``img`` moved by a sub-pixel (dx, dy), with fresh sensor noise (sigma 2 levels)."""
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    out = cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), borderMode=cv2.BORDER_REFLECT)
    noise = 2.0 * rng.standard_normal(out.shape, dtype=np.float32)
    return np.clip(out + noise, 0, 255).astype(np.uint8)


def centre(box: tuple) -> np.ndarray:
    return np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])


def test_box_frames_chin_and_brows_and_crop_is_128_grey(face_image: np.ndarray) -> None:
    with FaceTracker() as tr:
        t = tr.update(face_image, 0)
    assert t.found and t.detected and t.lost_for_frames == 0
    x0, y0, x1, y1 = t.box
    assert x1 - x0 == pytest.approx(y1 - y0), "square"
    # the oval spans x 245..395, y 100..300 (brows at about 164, chin at 300)
    assert x0 < 245 and x1 > 395 and y0 < 150 and y1 > 300 + 10, "chin and brows with margin"
    assert (x1 - x0) < 2.5 * 200, "but not the whole frame"
    assert t.crop.shape == (CROP_PX, CROP_PX) and t.crop.dtype == np.uint8


def test_box_is_still_on_a_still_face_and_follows_a_moving_one(face_image: np.ndarray) -> None:
    rng = np.random.default_rng(2)
    boxes, detections = [], 0
    with FaceTracker() as tr:
        for k in range(150):
            # still for 60 frames, then 1.5 px/frame to the right and 0.5 px/frame down
            dx, dy = (1.5 * (k - 60), 0.5 * (k - 60)) if k >= 60 else (0.0, 0.0)
            t = tr.update(shifted(face_image, dx, dy, rng), k * FRAME_NS)
            assert t.found, f"face lost at frame {k}"
            boxes.append(t.box)
            detections += t.detected
    c = np.array([centre(b) for b in boxes])
    side = np.array([b[2] - b[0] for b in boxes])
    still = slice(5, 60)
    assert c[still].std(axis=0).max() < 1.0, "jitter on a still face under a pixel"
    assert side[still].std() < 1.0
    # moving: the box keeps up within 3 px (filter lag at 95 px/s) and keeps its size
    expected = c[59] + np.stack([1.5 * np.arange(90), 0.5 * np.arange(90)], axis=1)
    err = np.abs(c[60:] - expected)
    assert err.max() < 3.0, f"worst lag {err.max():.2f} px"
    assert np.abs(side[60:] - side[59]).max() < 3.0
    assert detections <= 1 + 150 // FaceTrackConfig().redetect_every_frames + 1, (
        "the detector runs rarely; tracking does the rest"
    )


def test_lost_face_holds_the_last_box_then_none_then_recovers(
    face_image: np.ndarray, background: np.ndarray
) -> None:
    cfg = FaceTrackConfig(lost_hold_frames=4, lost_detect_every_frames=1)
    rng = np.random.default_rng(3)
    empty = cv2.GaussianBlur(background, (5, 5), 1.2)
    with FaceTracker(cfg) as tr:
        for k in range(10):
            last = tr.update(shifted(face_image, 0, 0, rng), k * FRAME_NS)
        assert last.found
        gone = [tr.update(shifted(empty, 0, 0, rng), (10 + k) * FRAME_NS) for k in range(8)]
        back = [tr.update(shifted(face_image, 0, 0, rng), (18 + k) * FRAME_NS) for k in range(3)]
    assert not any(t.found for t in gone)
    assert [t.lost_for_frames for t in gone] == list(range(1, 9))
    for t in gone[:4]:
        assert t.box == last.box and t.crop is not None
    for t in gone[4:]:
        assert t.box is None and t.crop is None
    assert back[0].found and back[0].detected
    assert np.abs(centre(back[-1].box) - centre(last.box)).max() < 3.0


def test_crop_is_sub_pixel_and_padded_at_the_edges() -> None:
    # four grey levels per pixel from x = 100 on; a 32 px box cropped at 32 px (scale 1)
    img = np.tile(np.clip(4 * (np.arange(W) - 100), 0, 255), (H, 1)).astype(np.uint8)
    a = crop_box(img, square_box(130.0, 200.0, 32.0), 32).astype(float)
    for shift_px, levels in ((0.25, 1.0), (0.5, 2.0), (1.0, 4.0)):
        b = crop_box(img, square_box(130.0 + shift_px, 200.0, 32.0), 32).astype(float)
        np.testing.assert_allclose(b - a, levels, atol=1e-9, err_msg=f"shift {shift_px} px")
    # box hanging over the left edge: the crop repeats column 0
    c = crop_box(img, square_box(10.0, 200.0, 128.0))
    assert c.shape == (CROP_PX, CROP_PX)
    assert (c[:, :40] == img[0, 0]).all()
    # a large box (pyramid path) still has the right size and mean
    d = crop_box(img, square_box(320.0, 200.0, 390.0))
    assert d.shape == (CROP_PX, CROP_PX)
    assert d.mean() == pytest.approx(img[:, 125:515].mean(), abs=2.0)


def test_jitter_box_stays_square_within_its_bounds() -> None:
    rng = np.random.default_rng(4)
    box = square_box(300.0, 200.0, 200.0)
    out = np.array([jitter_box(box, rng, shift_frac=0.05, scale_frac=0.1) for _ in range(2000)])
    side = out[:, 2] - out[:, 0]
    np.testing.assert_allclose(side, out[:, 3] - out[:, 1])
    assert side.min() >= 180 - 1e-9 and side.max() <= 220 + 1e-9
    c = (out[:, :2] + out[:, 2:]) / 2
    assert np.abs(c - [300, 200]).max() <= 10 + 1e-9
    assert c.std(axis=0).min() > 4, "the shifts use their range (uniform: 10/sqrt(3))"


@pytest.mark.parametrize("bad", [{"detector": "dlib"}, {"box_scale": 0.5}, {"crop_px": 4}])
def test_config_rejects_bad_values(bad: dict) -> None:
    with pytest.raises(ConfigError):
        FaceTrackConfig(**bad)


@pytest.mark.sim
def test_follows_a_rendered_sim_face() -> None:
    try:
        from sim.render import Renderer, oak_d_calibration
        from sim.subject import make_subject
    except ImportError as exc:
        pytest.skip(f"sim renderer not available: {exc}")
    subject = make_subject(3)
    renderer = Renderer(oak_d_calibration(), subject.rig, subject.palette)
    rng = np.random.default_rng(5)
    frame = renderer.render(np.zeros(52), [0, 0, 0, 0, 0, 600], 0.0, rng, with_depth=False)
    truth = np.asarray(frame.landmarks_2d)  # (68, 2) px
    boxes = []
    with FaceTracker() as tr:
        for k in range(40):
            dx = 2.0 * max(0, k - 10)
            t = tr.update(shifted(frame.bgr, dx, 0.0, rng), k * FRAME_NS)
            assert t.found, f"lost the sim face at frame {k}"
            boxes.append(t.box)
    x0, y0, x1, y1 = boxes[0]
    lo, hi = truth.min(axis=0), truth.max(axis=0)
    assert x0 < lo[0] and y0 < lo[1] and x1 > hi[0] and y1 > hi[1], "all 68 landmarks inside"
    moved = centre(boxes[-1]) - centre(boxes[9])
    assert moved[0] == pytest.approx(2.0 * 29, abs=3.0) and abs(moved[1]) < 2.0


def test_tracker_starts_while_another_thread_is_inside_opencvs_loader(
    face_image: np.ndarray, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The replay crash (`module 'cv2' has no attribute 'data'`): while one thread runs
    cv2's loader, ``sys.modules["cv2"]`` is the bare native extension (no ``cv2.data``) for
    a moment. That moment is made here on purpose and held for 0.2 s: a tracker started in
    it must wait for the real package and then find the face."""
    import sys
    import threading

    package = sys.modules["cv2"]
    assert hasattr(package, "data") and not hasattr(package._native, "data")
    monkeypatch.setitem(sys.modules, "cv2", package._native)  # the loader's window
    threading.Timer(0.2, lambda: sys.modules.__setitem__("cv2", package)).start()
    with FaceTracker() as tr:
        t = tr.update(face_image, 0)
    assert t.found and t.detected


def test_opencv_that_never_finishes_loading_is_a_clear_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import sys

    import inference.face_track as ft
    from capture.errors import MissingBackend

    monkeypatch.setitem(sys.modules, "cv2", sys.modules["cv2"]._native)
    monkeypatch.setattr(ft, "_OPENCV_WAIT_S", 0.05)
    with pytest.raises(MissingBackend, match="opencv") as e:
        FaceTracker()
    assert "reinstall" in (e.value.hint or "")
