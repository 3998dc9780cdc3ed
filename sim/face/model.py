""":class:`SimFace`: the sim's own face, as the renderer and the truth sidecar use it.

It has the renderer's per-vertex-material interface (``sim.render.FaceRigLike``):
``neutral_mm``, ``faces``, ``vertex_regions``, ``vertex_shade``, ``ao_vertices_mm``,
``shape(weights)`` and ``landmarks(vertices)``. Landmarks are the face's own semantic points
in the iBUG-68 layout (the layout the truth sidecar's ``landmarks_2d`` has always had):
the jaw line on the skin's frontal outline, brows on the brow hair's mid-line, the nose
ridge and the nostrils' base, the eyes' corners and lid margins on the lid shells' margins
(so they follow a blink), the outer lips on the vermilion border and the inner lips on the
two copies of the lip seam (points 61-63 on the upper lip, 65-67 on the lower).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from fitting.arkit import INDEX, N_BLENDSHAPES
from sim.face import eyes
from sim.face.articulation import Articulation
from sim.face.identity import Identity
from sim.face.mesh import BROW_Y, EYE_Y, FaceMesh, build_face_mesh, vermilion
from sim.face.regions import Region

F64 = npt.NDArray[np.float64]
N_LANDMARKS = 68
_SPEC = {
    Region.SKIN: 1.0, Region.LIPS: 1.6, Region.SCLERA: 1.4, Region.IRIS: 0.5,
    Region.PUPIL: 0.5, Region.BROW: 0.15, Region.MOUTH_INTERIOR: 0.3, Region.TEETH: 1.2,
    Region.TONGUE: 1.5, Region.NOSTRIL: 0.1, Region.EYELID_LINE: 0.5, Region.GUM: 1.2,
    Region.FRAME: 2.5, Region.BEARD: 0.25,
}  # fmt: skip
SPECULAR = np.array([_SPEC[Region(k)] for k in range(len(Region))], np.float64)


@dataclass(eq=False)
class SimFace:
    """One identity's face: mesh, materials, articulation and landmarks."""

    identity: Identity
    mesh: FaceMesh
    articulation: Articulation = field(repr=False)
    landmark_vertices: npt.NDArray[np.int64]
    ao_vertices_mm: F64 = field(repr=False)

    @property
    def name(self) -> str:
        return self.identity.name

    @property
    def neutral_mm(self) -> F64:
        return self.mesh.vertices

    @property
    def faces(self) -> npt.NDArray[np.int64]:
        return self.mesh.faces

    @property
    def vertex_regions(self) -> npt.NDArray[np.uint8]:
        return self.mesh.regions

    @property
    def vertex_albedo_bgr(self) -> F64:
        return self.mesh.albedo_bgr

    @property
    def vertex_specular(self) -> F64:
        """Specular weight per vertex: wet lips, tongue and teeth shine; the curved cornea
        would spread a painted disc's strong highlight over the whole iris, so it is milder."""
        return SPECULAR[self.mesh.regions]

    @property
    def ao_fixed(self) -> F64:
        """Occlusion of the parts that move under others (eyeballs, lids): fixed, not baked
        at one pose; NaN elsewhere (baked)."""
        out = np.full(self.mesh.vertices.shape[0], np.nan)
        for name, sl in self.mesh.part_slices.items():
            if name.startswith("eyeball"):
                out[sl] = 0.75
            elif name.startswith("lid"):
                out[sl] = 0.9
        return out

    @property
    def provenance(self) -> str:
        return json.dumps({"generator": "sim.face", "seed": self.identity.seed})

    def shape(self, weights: npt.ArrayLike) -> F64:
        """Vertices (V, 3) in the head frame (mm) for 52 ARKit weights.

        Raises:
            ConfigError: not 52 weights.
        """
        return self.articulation.shape(weights)

    def landmarks(self, vertices: F64) -> F64:
        """(68, 3) iBUG-68 points of a vertex array from :meth:`shape`."""
        return np.asarray(vertices)[self.landmark_vertices]

    def landmarks_batch(self, weights: npt.ArrayLike) -> F64:
        """(N, 68, 3) landmarks for (N, 52) weights (the truth sidecar's, frame by frame)."""
        w = np.asarray(weights, dtype=np.float64).reshape(-1, N_BLENDSHAPES)
        ids = self.landmark_vertices
        out = np.zeros((w.shape[0], N_LANDMARKS, 3))
        for k, row in enumerate(w):
            out[k] = self.articulation.shape(row, ids)
        return out


def build_face(identity: Identity) -> SimFace:
    """Build the face of ``identity`` (about a second)."""
    mesh = build_face_mesh(identity)
    art = Articulation(mesh)
    lm = _landmark_vertices(mesh)
    w = np.zeros(N_BLENDSHAPES)
    w[INDEX["jawOpen"]] = 0.7  # the occlusion is baked with the mouth open (see FaceRigLike)
    return SimFace(identity, mesh, art, lm, art.shape(w))


def _landmark_vertices(mesh: FaceMesh) -> npt.NDArray[np.int64]:
    idn = mesh.identity
    v = mesh.vertices
    sk = mesh.part_slices["skin"]
    skin_ids = np.arange(sk.start, sk.stop)
    lay = mesh.skin
    # candidate surface points: the outer skin (no inner lip rows), on the face
    inner = (lay.lip_side != 0) & (np.abs(lay.below_seam_mm) < 1e-9)
    outer = skin_ids[~inner]
    seam_set = np.concatenate([lay.seam_upper, lay.seam_lower])
    outer = np.setdiff1d(outer, skin_ids[seam_set])
    sv = v[outer]

    def nearest(x: float, y: float, z_max: float = -55.0) -> int:
        d = (sv[:, 0] - x) ** 2 + (sv[:, 1] - y) ** 2 + 1e6 * (sv[:, 2] > z_max)
        return int(outer[np.argmin(d)])

    ids: list[int] = []
    # 0-16: the frontal outline from the right ear level round the chin to the left
    chin_y = float(
        v[outer][np.abs(sv[:, 0]) < 2.0][:, 1][v[outer][np.abs(sv[:, 0]) < 2.0][:, 2] < -50.0].max()
    )
    top_y = EYE_Y + 8.0
    from sim.face.articulation import _vertex_normals

    nz = _vertex_normals(v, mesh.faces)[outer, 2]
    # on the outline as a camera in front sees it: the last points still turned towards it
    facing = (nz < -0.25) & (sv[:, 1] <= chin_y + 0.5) & (sv[:, 1] >= top_y - 6.0)
    cy = top_y
    ang = np.arctan2(sv[:, 1] - cy, sv[:, 0])
    rad = np.hypot(sv[:, 0], (sv[:, 1] - cy) * 0.75)
    for k in range(17):
        beta = np.pi - np.pi * k / 16.0  # pi: image left (-x) .. 0: image right
        target = np.pi / 2 + (beta - np.pi / 2) * 1.0
        da = np.abs(np.angle(np.exp(1j * (ang - target))))
        cand = facing & (da < np.radians(3.0))
        ids.append(int(outer[np.flatnonzero(cand)[np.argmax(rad[cand])]]))
    # 17-26: brows, outer to inner on the right (-x), inner to outer on the left
    a = idn.asymmetry
    for sx in (-1.0, 1.0):
        ex = sx * idn.eye_half_spacing_mm
        by = BROW_Y + idn.brow_height_mm + (a.brow_dy_mm if sx > 0 else 0.0)
        rels = (24.0, 15.0, 5.0, -4.0, -12.0) if sx < 0 else (-12.0, -4.0, 5.0, 15.0, 24.0)
        for rel in rels:
            x = ex + sx * rel
            ids.append(nearest(x, by - 3.0 * (1.0 - ((rel + 2.0) / 20.0) ** 2)))
    # 27-30: the nose ridge from the nasion to the tip; 31-35: under the nose
    near_mid = np.abs(sv[:, 0] - a.nose_dx_mm * 0.5) < 2.0
    band = near_mid & (sv[:, 1] > EYE_Y) & (sv[:, 1] < EYE_Y + 60.0)
    tip = int(outer[np.flatnonzero(band)[np.argmin(sv[band, 2])]])
    tip_y = float(v[tip, 1])
    for f in (0.0, 0.4, 0.72):
        ids.append(nearest(0.0, EYE_Y - 1.0 + f * (tip_y - EYE_Y + 1.0)))
    ids.append(tip)
    # the nostrils' base: the alae's lower ends either side, the subnasale in the middle
    for x, dy in ((-10.5, 1.5), (-5.0, 8.5), (0.0, 10.5), (5.0, 8.5), (10.5, 1.5)):
        ids.append(nearest(x * idn.nose_width + a.nose_dx_mm, tip_y + dy * idn.nose_length))
    # 36-47: eyes on the lid margins
    psi = np.linspace(-eyes.LID_PSI_MAX, eyes.LID_PSI_MAX, eyes.N_LID_ACROSS)

    def margin(side: str, upper: bool, at: float) -> int:
        part = mesh.part_slices[f"lid_{'upper' if upper else 'lower'}_{side}"]
        return part.start + int(np.argmin(np.abs(psi - at)))

    skin_v = v[outer]

    def in_sight(i: int) -> bool:
        # in front of the skin there (the corners of the opening tuck under it)
        d = (
            (skin_v[:, 0] - v[i, 0]) ** 2
            + (skin_v[:, 1] - v[i, 1]) ** 2
            + 1e6 * (skin_v[:, 2] > -40.0)
        )
        near = np.argsort(d)[:4]
        return bool(v[i, 2] < skin_v[near, 2].min() - 0.3)

    def canthus(side: str, sign: float) -> int:
        for f in np.linspace(0.97, 0.5, 24):
            i = margin(side, True, sign * f * eyes.CANTHUS_PSI)
            if in_sight(i):
                return i
        return margin(side, True, sign * 0.5 * eyes.CANTHUS_PSI)

    c = eyes.CANTHUS_PSI
    for side in ("right", "left"):
        ids += [canthus(side, -1.0), margin(side, True, -c / 3), margin(side, True, c / 3),
                canthus(side, 1.0), margin(side, False, c / 3), margin(side, False, -c / 3)]  # fmt: skip
    # 48-59: outer lips; 60-67: inner lips on the seams
    mw, my = mesh.mouth_corner_x, mesh.mouth_y
    seam_x = v[skin_ids[lay.seam_upper], 0]

    def corner(sx: float) -> int:
        d = (sv[:, 0] - sx * (mw + 0.5)) ** 2 + (sv[:, 1] - my) ** 2 + 1e6 * (sv[:, 2] > -55.0)
        return int(outer[np.argmin(d)])

    def border(x: float, upper: bool) -> int:
        up, lo = vermilion(idn, np.array([x]), my)
        return nearest(x, my - float(up[0]) if upper else my + float(lo[0]))

    def seam(x: float, upper: bool) -> int:
        k = int(np.argmin(np.abs(seam_x - x)))
        return int(skin_ids[(lay.seam_upper if upper else lay.seam_lower)[k]])

    ids.append(corner(-1.0))
    ids += [border(f * mw, True) for f in (-0.7, -0.3, 0.0, 0.3, 0.7)]
    ids.append(corner(1.0))
    ids += [border(f * mw, False) for f in (0.7, 0.3, 0.0, -0.3, -0.7)]
    ids.append(seam(-0.85 * mw, True))
    ids += [seam(f * mw, True) for f in (-0.4, 0.0, 0.4)]
    ids.append(seam(0.85 * mw, True))
    ids += [seam(f * mw, False) for f in (0.4, 0.0, -0.4)]
    out = np.array(ids, np.int64)
    assert out.shape == (N_LANDMARKS,)
    return out
