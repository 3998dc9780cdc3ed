"""RGB-D renderer of a synthetic face: ray casting on open3d's CPU ``RaycastingScene``.

One call of :meth:`Renderer.render` makes the colour frame of one instant and, when asked,
the depth frame of the same instant, registered to it (depth pixel (u, v) is the same ray as
colour pixel (u, v); one cast serves both). Stages, in data-flow order:

1. pose the rig: ``rig.shape(weights)`` in the head frame, then ``R @ p + t`` into the RGB
   camera frame (x right, y down, z forward, millimetres);
2. cast rays only inside the head's (and the occluder's) projected box; the rest of the frame
   is the analytic background wall, shaded once per renderer;
3. paint: ``rig.paint`` at the hits' *neutral* coordinates (barycentric interpolation), so
   painted features (pupils, lip line) stay sharp and move with the mesh;
4. shade: Lambert key + fill + ambient, Blinn-Phong specular, albedo from the palette
   (sRGB, linearised), in linear light, float32;
5. sensor: exposure, shot + read noise on a 12-bit raw scale, gamma to 8-bit BGR; the
   condition (``noisy``, ``dark``, ``blur``, ``occluded``) acts here or in step 2;
6. depth: z of the hits, holes at grazing angles, OAK-like stereo noise (disparity noise
   and 1/8-px disparity quantisation, so sigma_z grows with z squared), 1 mm quantisation.

The renderer holds numpy arrays, the rig and its configs only (the open3d scene is built per
frame, since the mesh deforms every frame), so it pickles: the sim device can render in a
worker process ahead of time. ``render`` draws all its randomness from the ``rng`` it is
given, so the same rng state gives the same frame. See ``docs/renderer.md`` for the models,
their parameters and the speed figures.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError, MissingBackend
from capture.messages import CameraCalibration
from fitting.geometry import axis_angle_to_matrix, project

CONDITIONS = ("clean", "noisy", "dark", "blur", "occluded")

# OAK-D colour camera (IMX378): 69 deg horizontal field of view over the 16:9 ISP output,
# which the 16:10 640x400 preview keeps across its width (Luxonis' OAK-D product page).
OAK_RGB_HFOV_DEG = 69.0
# OAK-D stereo baseline (the two OV9282 mono cameras).
OAK_BASELINE_MM = 75.0

_RAW_MAX = 4095.0  # 12-bit raw scale of the sensor model
_N_REGION_SLOTS = 32  # albedo table size: room for rig regions beyond those named today
_GEOM_HEAD = 0
_GEOM_OCCLUDER = 1
_COVERAGE_TORSO = 3


def oak_d_calibration(width: int = 640, height: int = 400) -> CameraCalibration:
    """Pinhole intrinsics like an OAK-D colour camera at ``width`` x ``height``.

    The focal length follows from the 69 deg horizontal field of view across the width;
    pixels are square and the principal point is the image centre (pixel centres at
    integers, so ``cx = (width - 1) / 2``). At 640x400 this gives fx = fy = 465.9 px: a head
    of about 230 mm chin to crown is about 180 px tall at 600 mm. No distortion: the sim's
    camera is the ideal pinhole a rectified OAK stream would be.

    Raises:
        ConfigError: a non-positive size.
    """
    if width <= 0 or height <= 0:
        raise ConfigError(
            f"camera size {width}x{height} is not positive",
            hint="Pass a positive width and height, e.g. 640x400.",
        )
    fx = (width / 2.0) / math.tan(math.radians(OAK_RGB_HFOV_DEG) / 2.0)
    return CameraCalibration(
        width=width, height=height, fx=fx, fy=fx, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0
    )


# --------------------------------------------------------------------------- configuration


def _unit3(v: tuple[float, float, float], name: str) -> None:
    if len(v) != 3 or not all(math.isfinite(c) for c in v) or math.hypot(*v) == 0.0:
        raise ConfigError(
            f"{name} must be a finite non-zero 3-vector, got {v}",
            hint="Give a direction like (-0.35, -0.45, -1.0).",
        )


@dataclass(frozen=True, slots=True)
class Lighting:
    """Studio lighting, in the RGB camera frame.

    Directions point from the subject towards the light (a key light upper left of the
    camera is about ``(-0.45, -0.6, -1)``: left, up, towards the camera). Intensities are
    in linear units where a white surface facing the key light at full intensity reaches
    ``key_intensity + ambient`` of the sensor's white.

    ``variation`` makes the light breathe over time like a real room (mains-free LED drift,
    a passing cloud, auto-exposure hunting): the overall level follows a sum of two slow
    sines of relative amplitude ``variation``, and the key direction wobbles by up to
    ``wobble_deg``; both are functions of ``t_s`` only, so a take is reproducible.
    """

    key_direction: tuple[float, float, float] = (-0.45, -0.6, -1.0)
    key_intensity: float = 0.85
    fill_direction: tuple[float, float, float] = (0.8, -0.1, -0.6)
    fill_intensity: float = 0.14
    ambient: float = 0.16
    specular: float = 0.10
    shininess: float = 28.0
    variation: float = 0.04
    variation_hz: float = 0.23
    wobble_deg: float = 3.0

    def __post_init__(self) -> None:
        _unit3(self.key_direction, "key_direction")
        _unit3(self.fill_direction, "fill_direction")
        for name in ("key_intensity", "fill_intensity", "ambient", "specular", "wobble_deg"):
            if not 0.0 <= getattr(self, name) <= 4.0:
                raise ConfigError(
                    f"lighting {name}={getattr(self, name)} is out of [0, 4]",
                    hint="Use a non-negative intensity in linear units.",
                )
        if not 1.0 <= self.shininess <= 500.0:
            raise ConfigError(
                f"shininess {self.shininess} is out of [1, 500]", hint="Skin is about 10-40."
            )
        if not 0.0 <= self.variation < 0.5 or self.variation_hz < 0.0:
            raise ConfigError(
                "lighting variation must be in [0, 0.5) with variation_hz >= 0",
                hint="A few percent (0.04) at well below 1 Hz looks like a room.",
            )


@dataclass(frozen=True, slots=True)
class SensorNoise:
    """Shot + read noise of the colour sensor, on a 12-bit raw scale (0..4095 DN).

    Shot noise: a pixel of ``s`` DN collected ``s * electrons_per_dn`` electrons, so its
    Poisson std is ``sqrt(s / electrons_per_dn)`` DN. Read noise adds ``read_noise_dn``.
    ``exposure`` maps linear scene white to raw DN (0.8 leaves headroom for highlights).
    Defaults are in the range of small-pixel CMOS sensors (IMX378: 1.55 um pixels, full
    well of a few thousand electrons, read noise of a few electrons) at moderate gain.

    ``auto_exposure`` meters on the face, as the OAK's auto-exposure with its region set
    to the face box does: the exposure is chosen once per renderer so the lit skin's mean
    linear luminance is ``ae_target`` (0.30: about sRGB 150), within
    [``ae_min``, ``ae_max``]. Exposure above ``ae_max_time`` is analog gain, not time, so
    it raises the noise (fewer electrons per DN): a dark-skinned subject gets a brighter,
    noisier frame and a blown-out wall, as in a real studio. Off, ``exposure`` is used.
    """

    exposure: float = 0.8
    electrons_per_dn: float = 1.2
    read_noise_dn: float = 4.0
    auto_exposure: bool = True
    ae_target: float = 0.30
    ae_min: float = 0.35
    ae_max: float = 6.0
    ae_max_time: float = 1.5

    def __post_init__(self) -> None:
        if not 0.0 < self.exposure <= 4.0:
            raise ConfigError(
                f"exposure {self.exposure} is out of (0, 4]",
                hint="0.8 maps scene white to 80% of the raw range.",
            )
        if self.electrons_per_dn <= 0.0 or self.read_noise_dn < 0.0:
            raise ConfigError(
                "electrons_per_dn must be positive and read_noise_dn >= 0",
                hint="Defaults: 1.2 e-/DN, 4 DN.",
            )
        if not (0.0 < self.ae_min <= self.ae_max <= 20.0 and 0.0 < self.ae_target < 1.0):
            raise ConfigError(
                "auto-exposure needs 0 < ae_min <= ae_max <= 20 and ae_target in (0, 1)",
                hint="Defaults: 0.35, 6.0, 0.30.",
            )
        if self.ae_max_time <= 0.0:
            raise ConfigError("ae_max_time must be positive", hint="Default 1.5.")


@dataclass(frozen=True, slots=True)
class DepthNoise:
    """An OAK-D-like stereo depth model.

    A depth z is measured as a disparity ``d = f * baseline / z`` (pixels, f the focal
    length at the depth resolution). The matcher's error is ``disparity_sigma_px`` of
    Gaussian noise, spatially correlated over ``correlation_px`` (block matching averages a
    window), then the disparity is quantised to ``1 / 2**subpixel_bits`` px (depthai's
    subpixel mode: 3 fractional bits by default). Both map to depth as
    ``dz = z**2 / (f * baseline) * dd``: at 600 mm with f = 466 px, a 0.1 px error is about
    1.0 mm and one 1/8 px step about 1.3 mm; at 1.7 m, 8.3 mm and 10 mm.

    Depth is dropped (0) where the surface is seen at more than ``grazing_deg`` from its
    normal (stereo matching fails on steep, foreshortened patches; the drop probability
    ramps up over the ``grazing_ramp_deg`` before it), beyond the disparity search range
    (``max_disparity_px``: 95 for depthai's default, a minimum depth of about 370 mm here)
    and beyond ``max_depth_mm``; ``dropout`` is the fraction of random speckle holes.
    The result is rounded to whole millimetres (uint16), as the OAK delivers it.
    """

    baseline_mm: float = OAK_BASELINE_MM
    disparity_sigma_px: float = 0.1
    correlation_px: int = 3
    subpixel_bits: int = 3
    max_disparity_px: float = 95.0
    max_depth_mm: float = 10_000.0
    grazing_deg: float = 78.0
    grazing_ramp_deg: float = 12.0
    dropout: float = 0.002

    def __post_init__(self) -> None:
        if self.baseline_mm <= 0.0 or self.disparity_sigma_px < 0.0:
            raise ConfigError(
                "baseline_mm must be positive and disparity_sigma_px >= 0",
                hint="OAK-D: 75 mm, about 0.1 px.",
            )
        if not 0 <= self.subpixel_bits <= 5 or not 1 <= self.correlation_px <= 15:
            raise ConfigError(
                "subpixel_bits must be in 0..5 and correlation_px in 1..15",
                hint="depthai: 3 fractional bits; a 3 px correlation.",
            )
        if (
            not 0.0 < self.grazing_deg <= 90.0
            or not 0.0 <= self.grazing_ramp_deg < self.grazing_deg
        ):
            raise ConfigError(
                "grazing_deg must be in (0, 90] and the ramp below it",
                hint="Default 78 deg with a 12 deg ramp.",
            )
        if self.max_disparity_px <= 0.0 or self.max_depth_mm <= 0.0:
            raise ConfigError(
                "max_disparity_px and max_depth_mm must be positive",
                hint="depthai: 95 px (190 with extended disparity), 10 m.",
            )
        if not 0.0 <= self.dropout < 0.5:
            raise ConfigError(f"dropout {self.dropout} is out of [0, 0.5)", hint="A few per mille.")


@dataclass(frozen=True, slots=True)
class Background:
    """What is behind and below the head, rendered once per renderer.

    A plastered wall: a plane ``distance_mm`` away on the optical axis, turned by
    ``yaw_deg`` so its depth varies across the frame, with a mottled texture of relative
    amplitude ``texture`` (seeded by ``seed``) so stereo and RGB see structure.

    With ``torso``, shoulders in a ``shirt_bgr`` shirt: an ellipsoid (semi-axes 190 x 150 x
    110 mm) under the neck of a head at ``head_at_mm`` (the take's nominal head position,
    camera frame), so the neck goes into a collar instead of ending in the air. The torso
    stays put while the head moves (it is part of the static background, composited by
    depth: the head is drawn only where it is in front of it).
    """

    distance_mm: float = 1700.0
    yaw_deg: float = 12.0
    albedo_bgr: tuple[int, int, int] = (170, 178, 184)
    texture: float = 0.10
    seed: int = 7
    torso: bool = True
    shirt_bgr: tuple[int, int, int] = (92, 74, 62)
    head_at_mm: tuple[float, float, float] = (0.0, 0.0, 600.0)

    def __post_init__(self) -> None:
        if not 300.0 <= self.distance_mm <= 9000.0:
            raise ConfigError(
                f"wall distance {self.distance_mm} mm is out of [300, 9000]",
                hint="A studio wall is 1.5-2 m behind the camera's subject.",
            )
        if abs(self.yaw_deg) > 60.0 or not 0.0 <= self.texture <= 0.5:
            raise ConfigError(
                "wall yaw must be within +-60 deg and texture in [0, 0.5]",
                hint="Defaults: 12 deg, 0.10.",
            )


@dataclass(frozen=True, slots=True)
class RenderConfig:
    """What to render and how the camera sees it.

    ``condition`` is one of :data:`CONDITIONS`:

    * ``clean``: studio light, the default sensor noise;
    * ``noisy``: ``noisy_gain`` times the read and shot noise (a high-ISO, cheap camera);
    * ``dark``: exposure times ``dark_exposure`` with the gain raised to match, so the
      image is darker *and* noisier (fewer photons for the same DN);
    * ``blur``: a motion blur of ``blur_motion_px`` at ``blur_angle_deg`` plus a defocus of
      ``blur_defocus_px`` (Gaussian sigma);
    * ``occluded``: a hand in front of the lower face, a real 3-D object, so the depth
      frame sees it too.

    ``cull_back_faces`` leaves faces turned away from the camera out of each frame's scene
    (exact for a closed mesh wound counter-clockwise seen from outside; turn it off for a
    rig whose inner surfaces are wound the other way). ``cast_threads`` is open3d's
    ``paint_features_only`` calls ``rig.paint`` only for hits on triangles where the rig
    paints anything but skin (found once, per renderer, by painting sample points of every
    triangle under extreme eye poses); elsewhere the label is skin. Off, every hit is
    painted (slower, for checking). ``cast_threads`` is open3d's
    ``nthreads`` for the cast (0: all cores; 1 in worker processes that each render a frame).

    Depth comes at the RGB resolution, as depthai's ``setDepthAlign(CAM_A)`` with the colour
    output size gives it: depth pixel (u, v) is colour pixel (u, v)'s ray, from the same cast.
    """

    width: int = 640
    height: int = 400
    condition: str = "clean"
    lighting: Lighting = field(default_factory=Lighting)
    sensor: SensorNoise = field(default_factory=SensorNoise)
    depth: DepthNoise = field(default_factory=DepthNoise)
    background: Background = field(default_factory=Background)
    optical_blur_px: float = 0.6
    noisy_gain: float = 3.5
    dark_exposure: float = 0.22
    blur_motion_px: float = 9.0
    blur_angle_deg: float = 20.0
    blur_defocus_px: float = 1.6
    cull_back_faces: bool = True
    paint_features_only: bool = True
    cast_threads: int = 0
    noise_bank_seed: int = 20200101

    def __post_init__(self) -> None:
        if self.condition not in CONDITIONS:
            raise ConfigError(
                f"unknown render condition {self.condition!r}",
                hint=f"Use one of {', '.join(CONDITIONS)}.",
            )
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise ConfigError(
                f"render size {self.width}x{self.height} is out of 16..4096",
                hint="The sim's default is 640x400.",
            )
        if not 0.0 <= self.optical_blur_px <= 3.0 or not 0.0 <= self.blur_defocus_px <= 10.0:
            raise ConfigError(
                "blur sigmas must be in [0, 3] (optical) and [0, 10] (defocus) px",
                hint="Defaults: 0.6 px, 1.6 px.",
            )
        if not 1.0 <= self.noisy_gain <= 20.0 or not 0.01 <= self.dark_exposure <= 1.0:
            raise ConfigError(
                "noisy_gain must be in [1, 20] and dark_exposure in [0.01, 1]",
                hint="Defaults: 3.5 and 0.22.",
            )
        if not 0 <= self.cast_threads <= 256:
            raise ConfigError(
                f"cast_threads {self.cast_threads} is out of 0..256", hint="0 uses every core."
            )
        if not 0.0 <= self.blur_motion_px <= 64.0:
            raise ConfigError(
                f"blur_motion_px {self.blur_motion_px} is out of [0, 64]",
                hint="A fast head turn smears about 5-15 px at 60 fps.",
            )


# --------------------------------------------------------------------------- results


@dataclass(frozen=True, slots=True)
class RenderResult:
    """One rendered instant.

    Attributes:
        bgr: H x W x 3 uint8, the colour frame.
        depth_mm: depth registered to ``bgr`` (H x W), uint16 millimetres along the optical axis (z, not ray length), 0 = no
            measurement; ``None`` when not asked for.
        landmarks_2d: 68 x 2 float pixels (x, y), the exact pinhole projection of the posed
            mesh's iBUG-68 landmark vertices (pixel centres at integers).
        landmarks_visible: 68 bools: in front of the camera, inside the frame and not hidden
            by the face itself or the occluder.
        landmarks_cam_mm: 68 x 3, the landmark vertices in the camera frame.
        face_box: (x0, y0, x1, y1) float pixels: the landmarks' bounding box, its top
            raised by a quarter of its height to take in the forehead, as detectors box a
            face.
        cast_box: (x0, y0, x1, y1) int pixels, half-open: where rays were cast this frame.
        coverage: H x W uint8, what each pixel sees: 0 the wall, 1 the head, 2 the
            occluder, 3 the torso (ground truth for segmentation, and for the tests).
    """

    bgr: npt.NDArray[np.uint8]
    depth_mm: npt.NDArray[np.uint16] | None
    landmarks_2d: npt.NDArray[np.float64]
    landmarks_visible: npt.NDArray[np.bool_]
    landmarks_cam_mm: npt.NDArray[np.float64]
    face_box: tuple[float, float, float, float]
    cast_box: tuple[int, int, int, int]
    coverage: npt.NDArray[np.uint8]


class FaceRigLike(Protocol):
    """What the renderer needs of a face: a mesh that deforms with 52 weights, landmarks,
    and its materials, in one of two ways.

    * Per-vertex materials (the sim's own face, ``sim.face.model.SimFace``): attributes
      ``vertex_regions`` (V,) uint8 material labels (they pick the specular weight) and
      ``vertex_albedo_bgr`` (V, 3) sRGB albedo; the renderer interpolates both between
      vertices, so features are geometry (an eyeball's iris and pupil, lids, teeth) with
      their own material, and no ``paint`` is called (the palette then only meters the
      exposure and colours the occluding hand). Optional: ``vertex_specular`` (V,), the
      specular weight per vertex (instead of the material's), ``ao_vertices_mm`` (V, 3), the
      pose the ambient occlusion is baked on (the sim face bakes with the mouth open, so
      teeth and cavity get their occlusion from the opening, not from closed lips), and
      ``ao_fixed`` (V,), an occlusion that replaces the baked one where finite (parts that
      move under others, as eyeballs and lids do).
    * Procedural paint (any rig with ``paint``, e.g. a fitting-side rig in its tests):
      ``paint(points_neutral_mm, weights)`` labels the hits at their neutral coordinates.
    """

    @property
    def neutral_mm(self) -> npt.NDArray[np.float64]: ...

    @property
    def faces(self) -> npt.NDArray[np.int32]: ...

    def shape(self, weights: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...

    def landmarks(self, vertices: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...

    def paint(
        self, points_neutral_mm: npt.NDArray[np.float64], weights: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.uint8]: ...


# --------------------------------------------------------------------------- helpers


def _srgb_to_linear(c: npt.ArrayLike) -> npt.NDArray[np.float32]:
    x = np.asarray(c, dtype=np.float64) / 255.0
    lin = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    return lin.astype(np.float32)


def _gamma_lut() -> npt.NDArray[np.uint8]:
    """12-bit linear raw to 8-bit sRGB, as a camera ISP's tone curve does."""
    x = np.arange(int(_RAW_MAX) + 1, dtype=np.float64) / _RAW_MAX
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)
    return np.clip(np.round(s * 255.0), 0, 255).astype(np.uint8)


def _normalise_rows(v: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    n = np.sqrt(np.einsum("ij,ij->i", v, v))
    n[n == 0.0] = 1.0
    return v / n[:, None]


def _face_normals(
    verts: npt.NDArray[np.float32], faces_t: npt.NDArray[np.intp]
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """Area-weighted face normals (F, 3) of ``verts`` (camera frame) and whether each face
    is turned towards the camera at the origin.

    Structure of arrays: one gather of the (3, V) coordinates by the (3, F) corner indices
    gives contiguous rows, so the cross product is nine 1-D products instead of
    ``np.cross``'s strided passes (about half the time)."""
    g = np.ascontiguousarray(verts.T)[:, faces_t]  # (xyz, corner, F)
    a = g[:, 1] - g[:, 0]
    b = g[:, 2] - g[:, 0]
    n = np.empty((faces_t.shape[1], 3), np.float32)
    n[:, 0] = a[1] * b[2] - a[2] * b[1]
    n[:, 1] = a[2] * b[0] - a[0] * b[2]
    n[:, 2] = a[0] * b[1] - a[1] * b[0]
    facing_dot = n[:, 0] * g[0, 0]
    facing_dot += n[:, 1] * g[1, 0]
    facing_dot += n[:, 2] * g[2, 0]
    return n, facing_dot < 0.0


def _hand_mesh() -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32]]:
    """A flat right hand (palm and four fingers, thumb out) in its own frame, mm.

    The palm faces -z (the camera), fingers point up (-y). Built from open3d's primitive
    spheres, squashed, so it has smooth normals and about 1.5k triangles.
    """
    import open3d as o3d

    parts: list[tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]] = []

    def ellipsoid(
        centre: tuple[float, float, float], radii: tuple[float, float, float], tilt_deg: float = 0.0
    ) -> None:
        m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=12)
        v = np.asarray(m.vertices) * np.asarray(radii)
        c, s = math.cos(math.radians(tilt_deg)), math.sin(math.radians(tilt_deg))
        v = v @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + np.asarray(centre)
        parts.append((v, np.asarray(m.triangles)))

    ellipsoid((0.0, 0.0, 0.0), (40.0, 52.0, 14.0))  # palm
    for i, (x, length) in enumerate(((-26.0, 34.0), (-8.5, 40.0), (8.5, 38.0), (25.0, 30.0))):
        # rooted inside the palm, side by side, a little spread
        ellipsoid((x, -36.0 - length * 0.75, 1.0), (9.5, length, 8.5), tilt_deg=(i - 1.5) * 2.5)
    ellipsoid((-44.0, 2.0, -3.0), (11.0, 30.0, 10.0), tilt_deg=-40.0)  # thumb
    vs, fs, base = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + base)
        base += len(v)
    return np.concatenate(vs).astype(np.float32), np.concatenate(fs).astype(np.uint32)


class _StageClock:
    """Adds the CPU seconds of the calling thread since the last lap to ``timings[name]``
    (a no-op without a dict). CPU, not wall: on a shared machine wall time measures the
    load; open3d's cast threads beyond the caller are not counted (bench with 1)."""

    def __init__(self, timings: dict[str, float] | None) -> None:
        self._timings = timings
        self._last = time.thread_time() if timings is not None else 0.0

    def lap(self, name: str) -> None:
        if self._timings is None:
            return
        now = time.thread_time()
        self._timings[name] = self._timings.get(name, 0.0) + now - self._last
        self._last = now


def _ambient_occlusion(
    neutral: npt.NDArray[np.float32],
    faces: npt.NDArray[np.uint32],
    incidence: Any,
    n_dirs: int = 24,
    reach_mm: float = 40.0,
) -> npt.NDArray[np.float32]:
    """Per-vertex ambient occlusion of the neutral mesh, baked once: the fraction of a
    cosine-weighted hemisphere of rays that escapes within ``reach_mm``.

    No shadow rays are cast per frame (that would double the cast); baked occlusion
    darkens eye sockets, nostrils, the mouth corners and under the chin, which is most of
    what a face detector reads as relief, and moves with the mesh since it is
    interpolated like the paint.
    """
    import open3d as o3d

    nv = neutral
    f = faces.astype(np.intp)
    fn = np.cross(nv[f[:, 1]] - nv[f[:, 0]], nv[f[:, 2]] - nv[f[:, 0]])
    vn = _normalise_rows(np.asarray(incidence @ fn, dtype=np.float32))
    gen = np.random.default_rng(12345)
    u1, u2 = gen.random(n_dirs), gen.random(n_dirs)
    local = np.stack(
        [
            np.sqrt(u1) * np.cos(2 * np.pi * u2),
            np.sqrt(u1) * np.sin(2 * np.pi * u2),
            np.sqrt(1.0 - u1),
        ],
        axis=1,
    ).astype(np.float32)
    # an orthonormal frame per vertex around its normal
    helper = np.where(np.abs(vn[:, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = _normalise_rows(np.cross(vn, helper).astype(np.float32))
    t2 = np.cross(vn, t1)
    dirs = (
        local[None, :, 0:1] * t1[:, None]
        + local[None, :, 1:2] * t2[:, None]
        + local[None, :, 2:3] * vn[:, None]
    )
    origins = np.broadcast_to((nv + 0.3 * vn)[:, None, :], dirs.shape)
    rays = np.concatenate([origins, dirs], axis=-1).reshape(-1, 6).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(nv), o3d.core.Tensor(faces))
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(-1, n_dirs)
    return (t_hit > reach_mm).mean(axis=1).astype(np.float32)


def _feature_faces(
    rig: FaceRigLike, neutral: npt.NDArray[np.float32], faces: npt.NDArray[np.intp]
) -> npt.NDArray[np.bool_]:
    """Triangles on which ``rig.paint`` may return anything but skin (label 0).

    Paint depends on the weights only through the eyes (lids, gaze), so the vertices,
    edge midpoints and centroids of every triangle are painted under neutral and
    extreme eye weights; a triangle any of whose samples is not skin, and every
    triangle sharing a vertex with one (features smaller than a triangle), is a
    feature triangle.
    """
    from fitting.arkit import index

    f = faces
    nv = neutral
    tri = nv[f]
    samples = np.concatenate(
        [
            nv,
            tri.mean(axis=1),
            0.5 * (tri[:, 0] + tri[:, 1]),
            0.5 * (tri[:, 1] + tri[:, 2]),
            0.5 * (tri[:, 2] + tri[:, 0]),
        ]
    ).astype(np.float64)
    variants: list[dict[str, float]] = [
        {},
        {"eyeWide": 1.0, "eyeLookUp": 1.0},
        {"eyeBlink": 0.35},
        {"eyeBlink": 0.7},
        {"eyeBlink": 1.0},
        {"eyeSquint": 1.0, "eyeLookDown": 1.0},
        {"eyeLookIn": 1.0},
        {"eyeLookOut": 1.0},
    ]
    feature = np.zeros(samples.shape[0], bool)
    for v in variants:
        w = np.zeros(52)
        for name, value in v.items():
            for side in ("Left", "Right"):
                w[index(name + side)] = value
        feature |= np.asarray(rig.paint(samples, w)) != 0
    n_v, n_f = nv.shape[0], f.shape[0]
    on_vertex = feature[:n_v]
    face_feat = on_vertex[f].any(axis=1)
    for k in range(4):
        face_feat |= feature[n_v + k * n_f : n_v + (k + 1) * n_f]
    # one ring: every triangle touching a vertex of a feature triangle
    ring = np.zeros(n_v, bool)
    ring[f[face_feat].reshape(-1)] = True
    return ring[f].any(axis=1)


@dataclass(frozen=True, slots=True)
class RigBake:
    """What a renderer precomputes from a rig alone; bake once per rig with :func:`bake_rig`
    and hand it to every renderer of that rig (one per condition, one per worker).

    Attributes:
        feature_faces: (F,) bool, triangles where ``paint`` may return anything but skin.
        vertex_occlusion: (V,) float32 in [0, 1], baked ambient occlusion (1 = open).
    """

    feature_faces: npt.NDArray[np.bool_]
    vertex_occlusion: npt.NDArray[np.float32]


def _has_materials(rig: Any) -> bool:
    return getattr(rig, "vertex_regions", None) is not None


def bake_rig(rig: FaceRigLike) -> RigBake:
    """Find the feature triangles (painted rigs only) and bake the ambient occlusion of
    ``rig`` (about a second for a 12 k-vertex mesh: ~280 k rays, plus ~1 M paint samples for
    a painted rig)."""
    neutral = np.ascontiguousarray(rig.neutral_mm, dtype=np.float32)
    faces = np.ascontiguousarray(rig.faces, dtype=np.uint32)
    incidence = _vertex_face_incidence(faces, neutral.shape[0])
    fixed = None
    if _has_materials(rig):
        feature = np.zeros(faces.shape[0], bool)
        ao_pose = getattr(rig, "ao_vertices_mm", None)
        if ao_pose is not None:
            neutral = np.ascontiguousarray(ao_pose, dtype=np.float32)
        fixed = getattr(rig, "ao_fixed", None)
    else:
        feature = _feature_faces(rig, neutral, faces.astype(np.intp))
    ao = _ambient_occlusion(neutral, faces, incidence)
    if fixed is not None:
        fixed = np.asarray(fixed, np.float32)
        ao = np.where(np.isfinite(fixed), fixed, ao).astype(np.float32)
    return RigBake(feature_faces=feature, vertex_occlusion=ao)


def _vertex_face_incidence(faces: npt.NDArray[np.uint32], n_vertices: int) -> Any:
    """(V x F) sparse 0/1 matrix: area-weighted face normals summed per vertex by one
    product per frame instead of a Python loop."""
    from scipy import sparse

    rows = faces.astype(np.intp).reshape(-1)
    cols = np.repeat(np.arange(faces.shape[0]), 3)
    return sparse.csr_matrix(
        (np.ones(rows.size, np.float32), (rows, cols)), shape=(n_vertices, faces.shape[0])
    )


# --------------------------------------------------------------------------- renderer


class Renderer:
    """Renders a face rig through an OAK-D-like RGB-D camera.

    Args:
        calibration: the RGB camera; its size must equal the config's.
        rig: the face rig (``fitting.rig.FaceRig`` or anything with its interface).
        palette: albedo per region label, ``{Region: (b, g, r)}`` in sRGB 0-255.
        config: what to render; defaults to a clean 640x400 studio frame.
        bake: the rig's :func:`bake_rig` result, shared between renderers of one rig;
            baked here when not given.

    Raises:
        ConfigError: calibration and config sizes differ, the rig's arrays are malformed,
            or ``bake`` belongs to another mesh.
    """

    def __init__(
        self,
        calibration: CameraCalibration,
        rig: FaceRigLike,
        palette: Mapping[Any, tuple[int, int, int]],
        config: RenderConfig | None = None,
        bake: RigBake | None = None,
    ) -> None:
        self.calibration = calibration
        self.rig = rig
        self.palette = dict(palette)
        self.config = config if config is not None else RenderConfig()
        cfg = self.config
        if (calibration.width, calibration.height) != (cfg.width, cfg.height):
            raise ConfigError(
                f"calibration is {calibration.width}x{calibration.height}, "
                f"the render config {cfg.width}x{cfg.height}",
                hint="Use calibration.scaled(width, height) or oak_d_calibration(width, height).",
            )
        faces = np.asarray(rig.faces)
        neutral = np.asarray(rig.neutral_mm)
        if faces.ndim != 2 or faces.shape[1] != 3 or neutral.ndim != 2 or neutral.shape[1] != 3:
            raise ConfigError(
                "the rig's faces must be (F, 3) and neutral_mm (V, 3)",
                hint="Build the rig with fitting.rig.generic_rig().",
            )
        self._faces = np.ascontiguousarray(faces, dtype=np.uint32)
        self._faces_i = self._faces.astype(np.intp)
        self._faces_t = np.ascontiguousarray(self._faces_i.T)
        self._neutral = np.ascontiguousarray(neutral, dtype=np.float32)
        n_vertices = neutral.shape[0]

        self._incidence = _vertex_face_incidence(self._faces, n_vertices)
        if bake is None:
            bake = bake_rig(rig)
        elif bake.feature_faces.shape != (faces.shape[0],) or bake.vertex_occlusion.shape != (
            n_vertices,
        ):
            raise ConfigError(
                "the rig bake does not match the rig's mesh",
                hint="Bake with bake_rig(rig) for this very rig.",
            )
        self.bake = bake

        # Albedo (linear) and specular weight per region label.
        self._albedo = np.full((_N_REGION_SLOTS, 3), 0.35, np.float32)
        self._spec_weight = np.ones(_N_REGION_SLOTS, np.float32)
        for region, bgr in self.palette.items():
            idx = int(region)
            if not 0 <= idx < _N_REGION_SLOTS:
                raise ConfigError(
                    f"palette region {region!r} is out of 0..{_N_REGION_SLOTS - 1}",
                    hint="Palette keys are fitting.rig.Region labels.",
                )
            name = getattr(region, "name", "")
            # Light the paint cannot get: the eyeball sits in its socket under the lid and
            # the teeth and tongue inside the mouth, which shadow rays would show; the rig's
            # surface is painted flat, so their albedo is dimmed by a fixed factor instead.
            recess = {
                "SCLERA": 0.62,
                "IRIS": 0.8,
                "MOUTH_INTERIOR": 0.6,
                "TEETH": 0.7,
                "TONGUE": 0.75,
            }.get(name, 1.0)
            self._albedo[idx] = _srgb_to_linear(bgr) * np.float32(recess)
            self._spec_weight[idx] = {
                "SCLERA": 3.0,
                "IRIS": 3.5,
                "PUPIL": 3.5,
                "LIPS": 1.6,
                "BROW": 0.15,
                "MOUTH_INTERIOR": 0.2,
                "TONGUE": 1.5,
                "TEETH": 1.5,
                "NOSTRIL": 0.1,
                "BEARD": 0.2,
                "GUM": 1.2,
                "FRAME": 2.5,
            }.get(name, 1.0)
        # A face with per-vertex materials: linear albedo and specular weight per vertex
        # (geometry carries the features, so no recess dimming and no paint).
        self._vertex_material: npt.NDArray[np.float32] | None = None
        if _has_materials(rig):
            reg = np.asarray(rig.vertex_regions, np.intp)
            albedo = np.asarray(rig.vertex_albedo_bgr, np.float64)
            if reg.shape != (n_vertices,) or albedo.shape != (n_vertices, 3):
                raise ConfigError(
                    "vertex_regions (V,) and vertex_albedo_bgr (V, 3) must match the vertices",
                    hint="Build the face with sim.face.model.build_face().",
                )
            mat = np.empty((n_vertices, 4), np.float32)
            mat[:, :3] = _srgb_to_linear(np.clip(albedo, 0.0, 255.0))
            spec = getattr(rig, "vertex_specular", None)
            mat[:, 3] = self._spec_weight[reg] if spec is None else np.asarray(spec, np.float32)
            self._vertex_material = mat
        skin = self._albedo[0].copy()
        self._hand_albedo = (skin * np.array([0.95, 0.97, 1.06], np.float32)).astype(np.float32)

        # Rays through every pixel centre, direction (x/z, y/z, 1): then t_hit is the depth z.
        h, w = cfg.height, cfg.width
        u = (np.arange(w, dtype=np.float32) - np.float32(calibration.cx)) / np.float32(
            calibration.fx
        )
        v = (np.arange(h, dtype=np.float32) - np.float32(calibration.cy)) / np.float32(
            calibration.fy
        )
        self._rays = np.zeros((h, w, 6), np.float32)
        self._rays[..., 3] = u[None, :]
        self._rays[..., 4] = v[:, None]
        self._rays[..., 5] = 1.0
        # unit vectors from each pixel's surface point back to the camera, for the shading
        self._view = (
            -self._rays[..., 3:6] / np.linalg.norm(self._rays[..., 3:6], axis=-1)[..., None]
        )
        self._gamma = _gamma_lut()
        self._bg_linear, self._bg_z, self._bg_cos, self._bg_coverage = self._background()
        self._hand_vertices, self._hand_faces = (
            _hand_mesh() if cfg.condition == "occluded" else (None, None)
        )
        self._bank: npt.NDArray[np.float32] | None = None
        self._feature_faces = bake.feature_faces if cfg.paint_features_only else None
        self._ao = bake.vertex_occlusion
        self._exposure = self._metered_exposure()

    # Pickling: the noise bank is regenerated from its seed, not shipped (it is 6 MB).
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_bank"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    # ------------------------------------------------------------------ set-up

    def _background(
        self,
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.uint8],
    ]:
        """The wall and the torso: linear radiance (H, W, 3), depth z (H, W), |cos| to the
        view ray and the coverage label (0 wall, 3 torso)."""
        import cv2

        cfg, bgc = self.config, self.config.background
        h, w = cfg.height, cfg.width
        yaw = math.radians(bgc.yaw_deg)
        normal = np.array([math.sin(yaw), 0.0, -math.cos(yaw)], np.float32)  # towards camera
        d = self._rays[..., 3:6]
        # plane n . p = n . (0, 0, D)
        t = (normal[2] * bgc.distance_mm) / (d @ normal)
        z = t.astype(np.float32)
        view = -d / np.linalg.norm(d, axis=-1, keepdims=True)
        cos_view = np.abs(view @ normal).astype(np.float32)

        rng = np.random.default_rng(bgc.seed)
        coarse = cv2.resize(
            rng.standard_normal((h // 24 + 2, w // 24 + 2)).astype(np.float32),
            (w, h),
            interpolation=cv2.INTER_CUBIC,
        )
        mid = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 3.0)
        fine = rng.standard_normal((h, w)).astype(np.float32)
        tex = 1.0 + bgc.texture * (0.6 * coarse + 2.0 * mid + 0.25 * fine)
        albedo = _srgb_to_linear(bgc.albedo_bgr)[None, None, :] * tex[..., None]
        lit = cfg.lighting
        key = np.asarray(lit.key_direction, np.float32)
        key /= np.linalg.norm(key)
        # The key light is a spot on the subject: the wall behind falls off away from it.
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        falloff = np.exp(-(((xx - 0.45 * w) / (0.9 * w)) ** 2 + ((yy - 0.35 * h) / (0.9 * h)) ** 2))
        shade = lit.ambient + 0.75 * lit.key_intensity * max(float(normal @ key), 0.0) * falloff
        linear = (albedo * shade[..., None]).astype(np.float32)
        coverage = np.zeros((h, w), np.uint8)
        if bgc.torso:
            self._add_torso(linear, z, cos_view, coverage, tex, key)
        return linear, z, cos_view, coverage

    def _add_torso(
        self,
        linear: npt.NDArray[np.float32],
        z: npt.NDArray[np.float32],
        cos_view: npt.NDArray[np.float32],
        coverage: npt.NDArray[np.uint8],
        tex: npt.NDArray[np.float32],
        key: npt.NDArray[np.float32],
    ) -> None:
        """Cast the torso once over the whole frame and paint it into the background."""
        import open3d as o3d

        bgc, lit = self.config.background, self.config.lighting
        m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=40)
        # under the neck: the top of the ellipsoid at 150 mm below the head centre, its
        # centre 50 mm behind it (the neck is behind the face)
        v = np.asarray(m.vertices) * np.array([190.0, 150.0, 110.0]) + np.array([0.0, 300.0, 50.0])
        v = (v + np.asarray(bgc.head_at_mm)).astype(np.float32)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(np.asarray(m.triangles, np.uint32)))
        hit = scene.cast_rays(o3d.core.Tensor(self._rays))
        t_hit = hit["t_hit"].numpy()
        on = np.isfinite(t_hit) & (t_hit < z)
        if not on.any():
            return
        n = hit["primitive_normals"].numpy()[on]
        d = self._rays[..., 3:6][on]
        view = -_normalise_rows(d)
        nv = np.abs(np.einsum("ij,ij->i", n, view))
        fill = np.asarray(lit.fill_direction, np.float32)
        fill /= np.linalg.norm(fill)
        diffuse = (
            lit.ambient * (0.55 + 0.45 * nv)
            + lit.key_intensity * np.clip(n @ key, 0.0, None)
            + lit.fill_intensity * np.clip(n @ fill, 0.0, None)
        )
        weave = 1.0 + 0.3 * (tex[on] - 1.0)  # a faint fabric texture
        shirt = _srgb_to_linear(bgc.shirt_bgr)
        linear[on] = shirt[None, :] * (diffuse * weave)[:, None]
        z[on] = t_hit[on]
        cos_view[on] = nv
        coverage[on] = _COVERAGE_TORSO

    def _metered_exposure(self) -> float:
        """The exposure: face-metered (see :class:`SensorNoise`) or the configured one."""
        sens, lit = self.config.sensor, self.config.lighting
        if not sens.auto_exposure:
            return sens.exposure
        b, g, r = (float(c) for c in self._albedo[0])
        luma = 0.0722 * b + 0.7152 * g + 0.2126 * r
        # mean shading over a frontal face: the key and fill at their average incidence
        shade = 0.9 * lit.ambient + 0.6 * lit.key_intensity + 0.3 * lit.fill_intensity
        return float(np.clip(sens.ae_target / max(luma * shade, 1e-6), sens.ae_min, sens.ae_max))

    def _noise_bank(self) -> npt.NDArray[np.float32]:
        """Standard normal samples drawn once; each frame reads it at an rng-drawn offset.

        Drawing 768k Gaussians per frame costs about 8 ms, more than the whole shading; a
        bank of three frames' worth read at a random offset gives noise that is white within
        a frame and changes every frame, at the cost of a copy.
        """
        if self._bank is None:
            n = self.config.height * self.config.width * 3
            gen = np.random.default_rng(self.config.noise_bank_seed)
            self._bank = gen.standard_normal(3 * n + 7, dtype=np.float32)
        return self._bank

    def _noise(self, shape: tuple[int, ...], rng: np.random.Generator) -> npt.NDArray[np.float32]:
        bank = self._noise_bank()
        n = int(np.prod(shape))
        start = int(rng.integers(0, bank.size - n))
        return bank[start : start + n].reshape(shape)

    # ------------------------------------------------------------------ per frame

    def light_gain(self, t_s: float) -> float:
        """The overall light level at ``t_s`` (1 = nominal)."""
        lit = self.config.lighting
        p = 2.0 * math.pi * lit.variation_hz * t_s
        return 1.0 + lit.variation * (0.7 * math.sin(p) + 0.3 * math.sin(2.63 * p + 1.3))

    def _key_direction(self, t_s: float) -> npt.NDArray[np.float32]:
        lit = self.config.lighting
        key = np.asarray(lit.key_direction, np.float64)
        key /= np.linalg.norm(key)
        p = 2.0 * math.pi * lit.variation_hz * t_s
        wob = math.radians(lit.wobble_deg)
        r = axis_angle_to_matrix((wob * math.sin(0.71 * p + 0.4), wob * math.sin(0.53 * p), 0.0))
        return (r @ key).astype(np.float32)

    def _occluder(self, head_t_mm: npt.NDArray[np.float64], t_s: float) -> npt.NDArray[np.float32]:
        """The hand's vertices in the camera frame: in front of the lower right of the face
        (image left), 110 mm before the head centre, drifting slowly."""
        assert self._hand_vertices is not None
        a = 0.35 * math.sin(0.9 * t_s)
        r = axis_angle_to_matrix((0.25, 0.0, -0.45 + 0.08 * a)).astype(np.float32)
        offset = np.array([-40.0 + 8.0 * a, 35.0 + 5.0 * math.sin(0.6 * t_s), -120.0], np.float32)
        return self._hand_vertices @ r.T + (head_t_mm.astype(np.float32) + offset)

    def _cast_region(
        self, meshes: list[npt.NDArray[np.float32]], pad: int = 2
    ) -> tuple[tuple[int, int, int, int], npt.NDArray[np.intp]]:
        """Where rays can hit: the box (x0, y0, x1, y1, half-open) around the projected
        meshes, and the flat indices (into the box) of its pixels inside each mesh's
        projected convex hull, with a 1.5 px margin. A mesh's silhouette lies inside the
        hull of its projected vertices, so no ray outside can hit it (a test compares with
        a full-frame cast)."""
        import cv2

        cal = self.calibration
        projected = []
        for v in meshes:
            p = v[v[:, 2] > 1.0]
            if p.shape[0] >= 3:
                uv = np.empty((p.shape[0], 2), np.float32)
                uv[:, 0] = p[:, 0] / p[:, 2] * cal.fx + cal.cx
                uv[:, 1] = p[:, 1] / p[:, 2] * cal.fy + cal.cy
                projected.append(uv)
        if not projected:
            return (0, 0, 0, 0), np.zeros(0, np.intp)
        # the hull's bounds are the points' bounds, and reducing a few dozen hull points is
        # cheaper than axis-0 reductions over every projected vertex
        hulls = [cv2.convexHull(uv).reshape(-1, 2) for uv in projected]
        lo = np.min([h.min(axis=0) for h in hulls], axis=0)
        hi = np.max([h.max(axis=0) for h in hulls], axis=0)
        x0 = max(math.floor(float(lo[0])) - pad, 0)
        y0 = max(math.floor(float(lo[1])) - pad, 0)
        x1 = max(min(math.ceil(float(hi[0])) + pad + 1, cal.width), x0)
        y1 = max(min(math.ceil(float(hi[1])) + pad + 1, cal.height), y0)
        if x1 == x0 or y1 == y0:
            return (x0, y0, x1, y1), np.zeros(0, np.intp)
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        origin = np.array([x0, y0], np.float32)
        for h in hulls:
            hull = np.round((h - origin) * 16.0).astype(np.int32)[:, None, :]  # 4 bits
            cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
            cv2.polylines(mask, [hull], True, 1, thickness=3, lineType=cv2.LINE_8, shift=4)
        return (x0, y0, x1, y1), np.flatnonzero(mask.reshape(-1))

    def render(
        self,
        weights: npt.ArrayLike,
        head_pose: npt.ArrayLike,
        t_s: float,
        rng: np.random.Generator,
        with_depth: bool = True,
        timings: dict[str, float] | None = None,
    ) -> RenderResult:
        """Render the rig with ``weights`` (52 ARKit coefficients) at ``head_pose``
        (rx ry rz in radians, tx ty tz in mm; camera point = R @ head point + t) at time
        ``t_s`` (drives the lighting drift and the occluder's motion).

        Pure apart from drawing from ``rng``: the same inputs and rng state give the same
        frame, in this process or a worker. ``timings``, when given, gets each stage's
        seconds added to it (``pose``, ``cast``, ``paint``, ``shade``, ``sensor``,
        ``depth``, ``landmarks``), for the benchmark.

        Raises:
            ConfigError: weights not 52 values or a pose not 6 finite values.
            MissingBackend: open3d is not installed.
        """
        try:
            import open3d as o3d
        except ImportError as exc:  # pragma: no cover - open3d is a core dependency
            raise MissingBackend(
                "open3d", hint="pip install open3d-cpu (Linux x86_64) or open3d"
            ) from exc

        clock = _StageClock(timings)
        cal = self.calibration
        w52 = np.asarray(weights, dtype=np.float64).reshape(-1)
        pose = np.asarray(head_pose, dtype=np.float64).reshape(-1)
        if w52.shape != (52,) or pose.shape != (6,) or not np.isfinite(pose).all():
            raise ConfigError(
                f"render needs 52 weights and 6 finite pose numbers, got {w52.shape}, {pose.shape}",
                hint="Pose is rx ry rz (rad) tx ty tz (mm).",
            )
        r = axis_angle_to_matrix(pose[:3])
        t = pose[3:]

        # 1. pose
        verts_head = np.asarray(self.rig.shape(w52), dtype=np.float64)
        verts = (verts_head @ r.T + t).astype(np.float32)
        lm_cam = np.asarray(self.rig.landmarks(verts_head), dtype=np.float64) @ r.T + t
        clock.lap("pose")

        face_normals, facing = _face_normals(verts, self._faces_t)
        if self.config.cull_back_faces:
            # A ray from the camera enters a closed, outward-wound surface through a face
            # turned towards it, so faces turned away can never be a first hit; dropping them
            # halves the BVH the scene builds every frame.
            scene_faces = np.flatnonzero(facing)
        else:
            scene_faces = np.arange(self._faces.shape[0])

        # 2. cast, inside the projected box of the head (and the hand)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(verts), o3d.core.Tensor(np.take(self._faces, scene_faces, axis=0))
        )
        hand = None
        if self._hand_vertices is not None:
            hand = self._occluder(t, t_s)
            scene.add_triangles(o3d.core.Tensor(hand), o3d.core.Tensor(self._hand_faces))
        (x0, y0, x1, y1), cand = self._cast_region([verts] if hand is None else [verts, hand])
        bw = x1 - x0

        linear = self._bg_linear.copy()
        z_img = self._bg_z.copy() if with_depth else None
        cos_img = self._bg_cos.copy() if with_depth else None
        coverage = self._bg_coverage.copy()
        if cand.size:
            # flat frame indices of the candidate pixels: gathers and scatters go straight
            # to the frame arrays, with no box-sized copies in and out
            pix = (cand // bw + y0) * cal.width + (cand % bw + x0)
            rays = np.take(self._rays.reshape(-1, 6), pix, axis=0)  # take: 4x fancy indexing
            hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.config.cast_threads)
            t_hit = hit["t_hit"].numpy()
            # hits in front of the background (the torso is in it, the wall far behind)
            local = np.flatnonzero(t_hit < np.take(self._bg_z, pix))  # inf (a miss) fails
            sel = pix[local]  # indices into the frame
            clock.lap("cast")
            if sel.size:
                rgb, cos_v = self._shade(
                    local, sel, hit, face_normals, scene_faces, w52, t_s, clock
                )
                linear.reshape(-1, 3)[sel] = rgb
                geom = np.take(hit["geometry_ids"].numpy(), local)
                coverage.reshape(-1)[sel] = geom.astype(np.uint8) + 1
                if z_img is not None and cos_img is not None:
                    z_img.reshape(-1)[sel] = t_hit[local]
                    cos_img.reshape(-1)[sel] = cos_v
                clock.lap("shade")

        # 5. sensor
        bgr = self._sensor(linear, (x0, y0, x1, y1), t_s, rng)
        clock.lap("sensor")

        # 6. depth
        depth = None
        if z_img is not None and cos_img is not None:
            depth = self._depth(z_img, cos_img, rng)
            clock.lap("depth")

        visible = self._landmark_visibility(scene, lm_cam)
        lm2d = project(lm_cam, cal)
        lx0, ly0 = lm2d.min(axis=0)
        lx1, ly1 = lm2d.max(axis=0)
        face_box = (float(lx0), float(ly0 - 0.25 * (ly1 - ly0)), float(lx1), float(ly1))
        clock.lap("landmarks")
        return RenderResult(
            bgr=bgr,
            depth_mm=depth,
            landmarks_2d=lm2d,
            landmarks_visible=visible,
            landmarks_cam_mm=lm_cam,
            face_box=face_box,
            cast_box=(x0, y0, x1, y1),
            coverage=coverage,
        )

    def _shade(
        self,
        sel: npt.NDArray[np.intp],
        pix: npt.NDArray[np.intp],
        hit: Mapping[str, Any],
        face_normals: npt.NDArray[np.float32],
        scene_faces: npt.NDArray[np.intp],
        w52: npt.NDArray[np.float64],
        t_s: float,
        clock: _StageClock,
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """Linear BGR and |cos(view, normal)| of the hit rays ``sel`` (indices into the cast),
        at the frame pixels ``pix`` (flat)."""
        lit = self.config.lighting
        geom = np.take(hit["geometry_ids"].numpy(), sel)
        prim = np.take(hit["primitive_ids"].numpy(), sel)
        on_head = geom == _GEOM_HEAD
        n_hits = sel.size
        view = np.take(self._view.reshape(-1, 3), pix, axis=0)
        hs = np.flatnonzero(on_head)
        all_head = hs.size == n_hits  # no occluder in view: no scatter into the hit arrays
        if not all_head:
            normal = np.empty((n_hits, 3), np.float32)
            albedo = np.empty((n_hits, 3), np.float32)
            spec_w = np.ones(n_hits, np.float32)
            occlusion = np.ones(n_hits, np.float32)

        if hs.size:
            face_ids = scene_faces[prim if all_head else prim[hs]]
            tri = np.take(self._faces_i, face_ids, axis=0)
            uv = np.take(hit["primitive_uvs"].numpy(), sel if all_head else sel[hs], axis=0)
            bary = np.empty((hs.size, 3), np.float32)
            bary[:, 1:] = uv
            bary[:, 0] = 1.0 - uv[:, 0] - uv[:, 1]

            def interpolate(attr: npt.NDArray[np.float32], rows: Any = slice(None)) -> Any:
                return np.einsum("nk,nkc->nc", bary[rows], np.take(attr, tri[rows], axis=0))

            # paint: neutral coordinates of the hits, only where anything but skin can be
            if self._vertex_material is not None:
                labels = None
            elif self._feature_faces is None:
                labels = np.asarray(
                    self.rig.paint(interpolate(self._neutral).astype(np.float64), w52), np.intp
                )
            else:
                labels = np.zeros(hs.size, np.intp)
                feat = np.flatnonzero(self._feature_faces[face_ids])
                if feat.size:
                    p_neutral = interpolate(self._neutral, feat).astype(np.float64)
                    labels[feat] = self.rig.paint(p_neutral, w52)
            clock.lap("paint")
            # smooth normals and baked occlusion in one gather: (V, 4) = normal, occlusion
            mat = self._vertex_material
            per_vertex = np.empty((self._ao.size, 4 if mat is None else 8), np.float32)
            per_vertex[:, :3] = self._incidence @ face_normals
            per_vertex[:, 3] = self._ao
            if mat is not None:
                per_vertex[:, 4:] = mat
            smooth = interpolate(per_vertex)
            if labels is None:
                head_albedo = np.ascontiguousarray(smooth[:, 4:7])
                head_spec_w = np.ascontiguousarray(smooth[:, 7])
            else:
                head_albedo = np.take(self._albedo, labels, axis=0)
                head_spec_w = np.take(self._spec_weight, labels)
            if all_head:
                normal = _normalise_rows(smooth[:, :3])
                occlusion = np.ascontiguousarray(smooth[:, 3])
                albedo, spec_w = head_albedo, head_spec_w
            else:
                normal[hs] = _normalise_rows(smooth[:, :3])
                occlusion[hs] = smooth[:, 3]
                albedo[hs] = head_albedo
                spec_w[hs] = head_spec_w
        if not all_head:
            os_ = np.flatnonzero(~on_head)
            normal[os_] = hit["primitive_normals"].numpy()[sel[os_]]
            albedo[os_] = self._hand_albedo
            spec_w[os_] = 0.6

        # Normals face the camera (a ray can graze a back face at the silhouette).
        nv = np.einsum("ij,ij->i", normal, view)
        normal[nv < 0.0] *= -1.0
        nv = np.abs(nv)
        key = self._key_direction(t_s)
        fill = np.asarray(lit.fill_direction, np.float32)
        fill /= np.linalg.norm(fill)
        nk = np.clip(normal @ key, 0.0, None)
        nf = np.clip(normal @ fill, 0.0, None)
        half = _normalise_rows(view + key[None, :])
        nh = np.clip(np.einsum("ij,ij->i", normal, half), 0.0, None)
        spec = lit.specular * lit.key_intensity * spec_w * np.power(nh, lit.shininess) * (nk > 0)
        # occlusion dims the ambient fully and the lights partly (no cast shadows)
        diffuse = lit.ambient * (0.55 + 0.45 * nv) * occlusion + (
            lit.key_intensity * nk + lit.fill_intensity * nf
        ) * (0.35 + 0.65 * occlusion)
        rgb = albedo * diffuse[:, None] + spec[:, None]
        return rgb.astype(np.float32), nv.astype(np.float32)

    def _landmark_visibility(
        self, scene: Any, lm_cam: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.bool_]:
        import open3d as o3d

        cal = self.calibration
        z = lm_cam[:, 2]
        front = z > 1.0
        zs = np.where(front, z, 1.0)
        x = lm_cam[:, 0] / zs * cal.fx + cal.cx
        y = lm_cam[:, 1] / zs * cal.fy + cal.cy
        inside = (
            front & (x >= -0.5) & (x <= cal.width - 0.5) & (y >= -0.5) & (y <= cal.height - 0.5)
        )
        rays = np.zeros((lm_cam.shape[0], 6), np.float32)
        rays[:, 3] = lm_cam[:, 0] / zs
        rays[:, 4] = lm_cam[:, 1] / zs
        rays[:, 5] = 1.0
        t_hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.config.cast_threads)[
            "t_hit"
        ].numpy()
        # The landmark is a vertex of the surface: the first hit is at it, within tolerance.
        return inside & (t_hit >= zs - 2.0)

    def _sensor(
        self,
        linear: npt.NDArray[np.float32],
        box: tuple[int, int, int, int],
        t_s: float,
        rng: np.random.Generator,
    ) -> npt.NDArray[np.uint8]:
        import cv2

        cfg = self.config
        x0, y0, x1, y1 = box
        # Optics: a slight blur of the rendered face (one sample per pixel aliases otherwise).
        if cfg.optical_blur_px > 0.0 and x1 - x0 > 4 and y1 - y0 > 4:
            m = 3
            xa, ya, xb, yb = (
                max(x0 - m, 0),
                max(y0 - m, 0),
                min(x1 + m, cfg.width),
                min(y1 + m, cfg.height),
            )
            linear[ya:yb, xa:xb] = cv2.GaussianBlur(
                linear[ya:yb, xa:xb], (0, 0), cfg.optical_blur_px
            )
        if cfg.condition == "blur":
            linear = self._blur(linear)

        sens = cfg.sensor
        exposure = self._exposure * self.light_gain(t_s)
        e_per_dn, read = sens.electrons_per_dn, sens.read_noise_dn
        if self._exposure > sens.ae_max_time:
            e_per_dn *= sens.ae_max_time / self._exposure  # the rest is analog gain
        if cfg.condition == "dark":
            exposure *= cfg.dark_exposure
            e_per_dn *= cfg.dark_exposure  # the gain rises to keep the DN scale
        elif cfg.condition == "noisy":
            e_per_dn /= cfg.noisy_gain**2
            read *= cfg.noisy_gain
        raw = linear
        raw *= np.float32(exposure * _RAW_MAX)
        np.clip(raw, 0.0, _RAW_MAX, out=raw)
        # sigma^2 = s / (e-/DN) + read^2, in DN
        sigma = raw * np.float32(1.0 / e_per_dn)
        sigma += np.float32(read * read)
        np.sqrt(sigma, out=sigma)
        sigma *= self._noise(raw.shape, rng)
        raw += sigma
        np.clip(raw, 0.0, _RAW_MAX, out=raw)
        return np.take(self._gamma, raw.astype(np.uint16))

    def _blur(self, linear: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        import cv2

        cfg = self.config
        n = max(round(cfg.blur_motion_px), 1)
        if n > 1:
            k = np.zeros((n, n), np.float32)
            a = math.radians(cfg.blur_angle_deg)
            c = (n - 1) / 2.0
            for s in np.linspace(-c, c, 4 * n):
                k[round(c + s * math.sin(a)), round(c + s * math.cos(a))] += 1.0
            k /= k.sum()
            linear = cv2.filter2D(linear, -1, k, borderType=cv2.BORDER_REFLECT)
        if cfg.blur_defocus_px > 0.0:
            linear = cv2.GaussianBlur(linear, (0, 0), cfg.blur_defocus_px)
        return linear

    def _depth(
        self,
        z: npt.NDArray[np.float32],
        cos_view: npt.NDArray[np.float32],
        rng: np.random.Generator,
    ) -> npt.NDArray[np.uint16]:
        import cv2

        dn = self.config.depth
        fb = float(self.calibration.fx) * dn.baseline_mm
        disp = np.float32(fb) / z
        if dn.disparity_sigma_px > 0.0:
            noise = self._noise(z.shape, rng).copy()
            k = dn.correlation_px
            if k > 1:
                # a k x k box mean of white noise has std 1/k: scale back to unit std
                noise = cv2.blur(noise, (k, k)) * np.float32(k)
            disp += noise * np.float32(dn.disparity_sigma_px)
        step = np.float32(2.0**dn.subpixel_bits)
        disp = np.round(disp * step) / step
        valid = (disp > 0.0) & (disp <= dn.max_disparity_px)
        # Grazing holes: certain beyond grazing_deg, ramping in over grazing_ramp_deg before.
        # Uniform draws only where a hole is possible (the silhouette band), so the cost
        # follows the face, not the frame.
        cos_hard = math.cos(math.radians(dn.grazing_deg))
        cos_soft = math.cos(math.radians(dn.grazing_deg - dn.grazing_ramp_deg))
        flat_valid = valid.reshape(-1)
        flat_cos = cos_view.reshape(-1)
        if cos_soft > cos_hard:
            ramp = np.flatnonzero(flat_cos < cos_soft)
            if ramp.size:
                p_drop = (cos_soft - flat_cos[ramp]) / (cos_soft - cos_hard)
                flat_valid[ramp[rng.random(ramp.size, dtype=np.float32) < p_drop]] = False
        else:
            flat_valid[flat_cos < cos_hard] = False
        # Speckle: isolated failed matches, a binomial count at uniform positions.
        n_speckle = int(rng.binomial(flat_valid.size, dn.dropout)) if dn.dropout > 0.0 else 0
        if n_speckle:
            flat_valid[rng.integers(0, flat_valid.size, n_speckle)] = False
        depth = np.zeros(z.shape, np.float32)
        np.divide(np.float32(fb), disp, out=depth, where=valid)
        depth[depth > dn.max_depth_mm] = 0.0
        return np.round(depth).astype(np.uint16)
