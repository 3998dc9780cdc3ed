"""ARKit-52 weights -> the sim face's vertices: a nonlinear articulation, not blendshapes.

Stages, in the order they act (each on the result of the one before):

1. local soft-tissue fields in the rest frame: the mouth corners travel on arcs (smile is a
   rotation about a point beside the nose, so the corner's path curves), frowns, dimples,
   stretches, the lips' own moves (upper up, lower down, shrug, press), the lips rolling
   in about their seam (each column about its own seam point), pucker and funnel, brows,
   cheeks, the nose; most responses saturate (``1 - (1 - w)^p``), none is a fixed vector
   times the weight alone once the later stages act on it;
2. correctives for common combinations: jaw with funnel, jaw with pucker, smile with jaw
   (products of the weights);
3. cheek puff: the cheeks inflate along their normals over a footprint that widens as
   they fill (a bulge of growing volume), the lips sealed;
4. the jaw: a rotation about the condyle hinge (an x axis in front of the ears) blended
   per vertex by its jaw weight (an angle, not a position, is blended), with the condyle
   sliding forward and down once the mouth opens past about a fifth; jawForward and
   jawLeft/Right move that frame; mouthClose turns the lower lip back up by the jaw's
   angle (lips meet when mouthClose = jawOpen), and the tongue rides the jaw;
5. lip contact: along the seam, wherever the lower lip would pass above the upper, both are
   pushed apart to meet (pressed lips compress, they never pass through each other);
6. the eyes: each eyeball turns with its gaze; the lid shells are rebuilt from their
   margins (``sim.face.eyes.lid_state``), which follow gaze, blink, squint and wide.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError
from fitting.arkit import INDEX, N_BLENDSHAPES
from sim.face import eyes
from sim.face.mesh import BROW_Y, EYE_Y, FaceMesh, gauss2, smoothstep, vermilion

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

JAW_OPEN_DEG = 21.0  # rotation at jawOpen = 1: about 35 mm between the incisors
CONDYLE_SLIDE_MM = 5.5  # forward glide of the condyle at full opening
JAW_SIDE_MM = 5.5
JAW_SIDE_DEG = 3.5
JAW_FORWARD_MM = 6.0
PUFF_MM = 9.0
TONGUE_OUT_MM = 22.0


@dataclass(frozen=True)
class _Act:
    """How much of a field acts: ``gain * f(w[index]) * w[times]`` where ``f`` eases out
    (``1 - (1 - w)^ease``, a response that saturates) and/or bends (``w^power``); a plain
    weight when both are 1. A class, not a closure: the renderer pickles the face."""

    index: int
    gain: float = 1.0
    ease: float = 1.0
    power: float = 1.0
    times: int = -1

    def __call__(self, w: F64) -> float:
        x = float(w[self.index])
        if self.ease != 1.0:
            x = 1.0 - (1.0 - min(max(x, 0.0), 1.0)) ** self.ease
        if self.power != 1.0:
            x = max(x, 0.0) ** self.power
        if self.times >= 0:
            x *= float(w[self.times])
        return self.gain * x


@dataclass
class _Field:
    """A translation field: ``p[ids] += act(w) * vectors``."""

    name: str
    ids: I64
    vectors: F64
    act: _Act


@dataclass
class _Turn:
    """A rotation field: vertex i turns about its own pivot by the angle ``a = act(w)``,
    weighted by a falloff: ``p += (cos a - 1) * perp_i + sin a * cross_i``, where ``perp_i``
    is the falloff times the vertex's offset from its pivot off the axis and ``cross_i`` the
    falloff times axis x offset (exact for falloff 1, a blend towards rest below it)."""

    name: str
    ids: I64
    perp: F64
    cross: F64
    act: _Act


def _weight(name: str) -> _Act:
    return _Act(INDEX[name])


class Articulation:
    """The articulation of one face mesh (see the module docstring). Build once; call
    :meth:`shape` per frame."""

    def __init__(self, mesh: FaceMesh) -> None:
        self.mesh = mesh
        self.neutral = mesh.vertices.astype(np.float64)
        sk = mesh.part_slices["skin"]
        self._skin = np.arange(sk.start, sk.stop)
        v = self.neutral[self._skin]
        self._x, self._y, self._z = v[:, 0], v[:, 1], v[:, 2]
        lay = mesh.skin
        self._lip_side = lay.lip_side
        self._below = lay.below_seam_mm
        self._my = mesh.mouth_y
        self._mw = mesh.mouth_corner_x
        self._corner_z = float(v[lay.seam_upper[[0, -1]], 2].mean())
        self._fields: list[_Field] = []
        self._turns: list[_Turn] = []
        self._build_fields()
        self._build_jaw_weights()
        self._build_puff()
        self._seam_u = self._skin[lay.seam_upper]
        self._seam_l = self._skin[lay.seam_lower]
        in_lip = (lay.lip_column >= 0) & (np.abs(lay.below_seam_mm) < 9.0)
        self._contact_ids = self._skin[in_lip]
        self._contact_col = lay.lip_column[in_lip]
        self._contact_side = lay.lip_side[in_lip]
        self._contact_fall = smoothstep(9.0, 0.0, np.abs(lay.below_seam_mm[in_lip]))
        self._eye_parts = []
        for k, side in enumerate(("right", "left")):
            self._eye_parts.append(
                (
                    side == "left",
                    mesh.eye_centres[k],
                    mesh.part_slices[f"eyeball_{side}"],
                    mesh.part_slices[f"lid_upper_{side}"],
                    mesh.part_slices[f"lid_lower_{side}"],
                )
            )
        self._plans: dict[bytes | None, _Plan] = {}
        t = mesh.part_slices["tongue"]
        self._tongue = np.arange(t.start, t.stop)
        self._tongue_centre = self.neutral[self._tongue].mean(axis=0)

    # ------------------------------------------------------------------ set-up

    def _add(self, name: str, fall: F64, vec: F64, act: _Act) -> None:
        keep = np.flatnonzero(fall > 1e-3)
        if keep.size:
            self._fields.append(_Field(name, self._skin[keep], fall[keep, None] * vec[keep], act))

    def _add_turn(self, name: str, fall: F64, pivots: F64, axis: F64, act: _Act) -> None:
        keep = np.flatnonzero(fall > 1e-3)
        if not keep.size:
            return
        q = self.neutral[self._skin[keep]] - pivots[keep]
        a = np.broadcast_to(axis, q.shape)
        perp = q - np.einsum("ij,ij->i", q, a)[:, None] * a
        cross = np.cross(a, q)
        f = fall[keep, None]
        self._turns.append(_Turn(name, self._skin[keep], f * perp, f * cross, act))

    def _build_fields(self) -> None:
        idn = self.mesh.identity
        x, y, z = self._x, self._y, self._z
        my, mw = self._my, self._mw
        front = smoothstep(-30.0, -70.0, z)
        n = x.size
        one = np.ones(n)
        lip_u = (self._lip_side < 0) | ((self._lip_side == 0) & (y < my))
        lip_l = (self._lip_side > 0) | ((self._lip_side == 0) & (y > my))
        up_h, lo_h = vermilion(idn, x, my)
        above = -self._below
        upper_lip = (
            lip_u
            * smoothstep(up_h + 7.0, up_h - 1.0, above)
            * smoothstep(mw + 6.0, mw - 4.0, np.abs(x))
        )
        lower_lip = (
            lip_l
            * smoothstep(lo_h + 8.0, lo_h - 1.0, self._below)
            * smoothstep(mw + 6.0, mw - 4.0, np.abs(x))
        )
        a = idn.asymmetry
        vec = lambda dx, dy, dz: np.tile([dx, dy, dz], (n, 1)).astype(float)  # noqa: E731
        for s, side in ((1.0, "Left"), (-1.0, "Right")):
            cx = s * mw
            corner = gauss2(x, y, cx, my, 13.0, 11.0) * front
            gain = a.smile_gain_left if s > 0 else a.smile_gain_right
            # smile: the corner turns about a point in and up from it, towards the cheekbone
            m = np.array([s * 0.5, -0.72, 0.45])
            m /= np.linalg.norm(m)
            out = np.array([s * 0.7, 0.55, 0.0])
            nrm = out - m * (m @ out)
            nrm /= np.linalg.norm(nrm)
            c = np.array([cx, my, self._corner_z])
            pivot = c - 30.0 * nrm
            axis = np.cross(c - pivot, m)
            axis /= np.linalg.norm(axis)
            i_smile = INDEX["mouthSmile" + side]
            self._add_turn("mouthSmile" + side, corner, np.tile(pivot, (n, 1)), axis,
                           _Act(i_smile, gain=0.36 * gain))  # fmt: skip
            self._add("mouthSmile" + side + ".cheek", gauss2(x, y, s * 40.0, my - 25.0, 13.0, 11.0) * front,
                      vec(0.0, -3.5, -1.5), _Act(i_smile, power=1.4))  # fmt: skip
            self._add("mouthFrown" + side, gauss2(x, y, cx, my, 10.0, 9.0) * front,
                      vec(s * 0.8, 5.5, 0.5), _weight("mouthFrown" + side))  # fmt: skip
            self._add("mouthDimple" + side, gauss2(x, y, cx, my, 7.0, 7.0) * front,
                      vec(s * 1.5, -0.5, 4.0), _weight("mouthDimple" + side))  # fmt: skip
            i_st = INDEX["mouthStretch" + side]
            self._add("mouthStretch" + side, gauss2(x, y, cx, my, 15.0, 12.0) * front,
                      vec(s * 7.0, 2.5, 1.5), _Act(i_st, ease=2.0))  # fmt: skip
            side_x = smoothstep(-s * 6.0, s * 8.0, x) if s > 0 else smoothstep(6.0, -8.0, x)
            # press: both lips' bodies push towards the seam; the contact stage stops the
            # seams from crossing, so the vermilion between compresses (and bulges a little)
            self._add("mouthPress" + side + ".upper", upper_lip * side_x,
                      vec(0.0, 2.6, -0.6), _weight("mouthPress" + side))  # fmt: skip
            self._add("mouthPress" + side + ".lower", lower_lip * side_x,
                      vec(0.0, -2.6, -0.6), _weight("mouthPress" + side))  # fmt: skip
            lobe = np.exp(-(((x - s * 9.0) / 12.0) ** 2))
            self._add("mouthLowerDown" + side, lower_lip * lobe, vec(0.0, 5.5, -0.8),
                      _weight("mouthLowerDown" + side))  # fmt: skip
            self._add("mouthUpperUp" + side, upper_lip * lobe, vec(0.0, -5.0, -1.0),
                      _weight("mouthUpperUp" + side))  # fmt: skip
            bgain = a.brow_gain_left if s > 0 else a.brow_gain_right
            ex = s * idn.eye_half_spacing_mm
            i_bd = INDEX["browDown" + side]
            self._add("browDown" + side, gauss2(x, y, s * 24.0, BROW_Y + 2.0, 15.0, 12.0) * front,
                      vec(-s * 2.5, 4.5, -0.8), _Act(i_bd, gain=bgain, ease=1.6))  # fmt: skip
            i_bo = INDEX["browOuterUp" + side]
            self._add("browOuterUp" + side, gauss2(x, y, s * 38.0, BROW_Y, 13.0, 13.0) * front,
                      vec(0.0, -6.0, 0.0), _Act(i_bo, gain=bgain, ease=1.4))  # fmt: skip
            self._add("browInnerUp" + side, gauss2(x, y, s * 13.0, BROW_Y, 12.0, 14.0) * front,
                      vec(0.0, -7.0, 0.0), _Act(INDEX["browInnerUp"], gain=bgain, ease=1.4))  # fmt: skip
            self._add("cheekSquint" + side, gauss2(x, y, s * 38.0, EYE_Y + 22.0, 14.0, 10.0) * front,
                      vec(0.0, -3.5, -1.2), _weight("cheekSquint" + side))  # fmt: skip
            self._add("eyeSquint" + side, gauss2(x, y, ex, EYE_Y + 12.0, 12.0, 5.0) * front,
                      vec(0.0, -1.5, -0.5), _weight("eyeSquint" + side))  # fmt: skip
            self._add("eyeWide" + side, gauss2(x, y, ex, EYE_Y - 13.0, 14.0, 6.0) * front,
                      vec(0.0, -1.5, 0.0), _weight("eyeWide" + side))  # fmt: skip
            self._add("eyeBlink" + side, gauss2(x, y, ex, EYE_Y - 12.0, 13.0, 5.0) * front,
                      vec(0.0, 1.0, 0.0), _weight("eyeBlink" + side))  # fmt: skip
            ny = EYE_Y + 47.0 * idn.nose_length
            self._add("noseSneer" + side + ".ala", gauss2(x, y, s * 12.0 * idn.nose_width, ny - 2.0, 7.0, 7.0) * front,
                      vec(0.0, -3.5, -0.5), _weight("noseSneer" + side))  # fmt: skip
            self._add("noseSneer" + side + ".side", gauss2(x, y, s * 13.0, EYE_Y + 22.0, 8.0, 10.0) * front,
                      vec(-s * 0.5, -2.5, -0.5), _weight("noseSneer" + side))  # fmt: skip
            # correctives: a smile on an open jaw rises less and widens more
            self._add("corrective.smile*jaw" + side, corner, vec(s * 2.0, 3.0, 0.0),
                      _Act(i_smile, times=INDEX["jawOpen"]))  # fmt: skip
            # mouthLeft/Right move the whole mouth to that side, round the face
            self._add("mouth" + side, gauss2(x, y, 0.0, my + 2.0, 24.0, 16.0) * front,
                      vec(s * 7.0, 0.0, 1.0), _weight("mouth" + side))  # fmt: skip
        # flat across the mouth (a super-gaussian in x): the corners move with the lips
        mouth = np.exp(-((x / (mw + 4.0)) ** 4) - ((y - my) / 13.0) ** 2) * front
        towards_mid = np.stack([-x, 0.0 * x, 0.0 * x], -1)
        self._add("mouthPucker", mouth, 0.45 * towards_mid + vec(0.0, 0.0, -7.5),
                  _Act(INDEX["mouthPucker"], ease=1.5))  # fmt: skip
        self._add("mouthFunnel", mouth, 0.3 * towards_mid + vec(0.0, 0.0, -5.5),
                  _Act(INDEX["mouthFunnel"], ease=1.5))  # fmt: skip
        mid = smoothstep(mw * 0.95, mw * 0.2, np.abs(x))
        self._add(
            "mouthFunnel.open.upper", upper_lip * mid, vec(0.0, -2.8, 0.0), _weight("mouthFunnel")
        )
        self._add(
            "mouthFunnel.open.lower", lower_lip * mid, vec(0.0, 3.5, 0.0), _weight("mouthFunnel")
        )
        jf = _Act(INDEX["jawOpen"], times=INDEX["mouthFunnel"])
        jp = _Act(INDEX["jawOpen"], times=INDEX["mouthPucker"])
        self._add("corrective.jaw*funnel", mouth, 0.2 * towards_mid + vec(0.0, 0.0, -2.0), jf)
        self._add("corrective.jaw*funnel.lower", lower_lip * mid, vec(0.0, -1.5, -1.5), jf)
        self._add("corrective.jaw*pucker", mouth, 0.15 * towards_mid + vec(0.0, 0.0, -2.5), jp)
        self._add("corrective.jaw*pucker.lower", lower_lip * mid, vec(0.0, -2.5, -1.0), jp)
        self._add("mouthShrugUpper", upper_lip, vec(0.0, -2.5, -1.5), _weight("mouthShrugUpper"))
        chin = np.maximum(lower_lip, gauss2(x, y, 0.0, my + 14.0, 20.0, 14.0) * lip_l) * front
        self._add("mouthShrugLower", chin, vec(0.0, -3.5, -2.5), _weight("mouthShrugLower"))
        self._add("browInnerUp.forehead", gauss2(x, y, 0.0, BROW_Y - 25.0, 30.0, 15.0) * front,
                  vec(0.0, -2.0, 0.0), _weight("browInnerUp"))  # fmt: skip
        self._add("cheekPuff.lips", gauss2(x, y, 0.0, my, 20.0, 8.0) * front, vec(0.0, 0.0, -1.5),
                  _weight("cheekPuff"))  # fmt: skip
        self._add("tongueOut.lip", lower_lip * mid, vec(0.0, 3.5, -1.0), _weight("tongueOut"))
        # lips roll in about their own seam: each column turns about its seam point
        lay = self.mesh.skin
        seam = self.neutral[self._skin[lay.seam_upper]]
        col = lay.lip_column
        pivots = np.zeros((n, 3))
        have = col >= 0
        pivots[have] = seam[col[have]] + np.array([0.0, 0.0, 2.5])
        xa = np.array([1.0, 0.0, 0.0])
        roll_u = have * (self._lip_side < 0) * smoothstep(up_h + 5.0, up_h - 1.0, above)
        roll_l = have * (self._lip_side > 0) * smoothstep(lo_h + 5.0, lo_h - 1.0, self._below)
        self._add_turn("mouthRollUpper", roll_u, pivots, xa,
                       _Act(INDEX["mouthRollUpper"], gain=-math.radians(65.0), ease=1.3))  # fmt: skip
        self._add_turn("mouthRollLower", roll_l, pivots, xa,
                       _Act(INDEX["mouthRollLower"], gain=math.radians(65.0), ease=1.3))  # fmt: skip
        # lips funnel outwards (the roll's opposite) a little
        self._add_turn("mouthFunnel.flare.upper", roll_u, pivots, xa,
                       _Act(INDEX["mouthFunnel"], gain=math.radians(18.0)))  # fmt: skip
        self._add_turn("mouthFunnel.flare.lower", roll_l, pivots, xa,
                       _Act(INDEX["mouthFunnel"], gain=-math.radians(18.0)))  # fmt: skip
        self._one = one

    def _build_jaw_weights(self) -> None:
        """Jaw weight per vertex (all parts) and the lower lip's mouthClose weight."""
        mesh = self.mesh
        n_all = self.neutral.shape[0]
        jaw = np.zeros(n_all)
        lip = np.zeros(n_all)
        x, y, z = self._x, self._y, self._z
        my, mw = self._my, self._mw
        line = my + 0.25 * np.clip(np.abs(x) - mw, 0.0, None)
        smooth = smoothstep(-4.0, 16.0, y - line)
        span = np.clip(1.0 - np.abs(x) / mw, 0.0, 1.0)
        k = smoothstep(0.0, 0.35, span) * (self._lip_side != 0)
        side = (self._lip_side > 0).astype(float)
        j = k * side + (1.0 - k) * smooth
        j *= 1.0 - smoothstep(108.0, 132.0, y)
        j *= smoothstep(8.0, -22.0, z)
        jaw[self._skin] = j
        lip_l = (self._lip_side > 0) * smoothstep(16.0, 3.0, self._below) * k
        lip[self._skin] = lip_l
        cav = mesh.part_slices["cavity"]
        cy = self.neutral[cav, 1]
        jaw[cav] = smoothstep(my - 2.0, my + 6.0, cy)
        jaw[mesh.part_slices["teeth_lower"]] = 1.0
        jaw[mesh.part_slices["tongue"]] = 1.0
        self._jaw_ids = np.flatnonzero(jaw > 1e-4)
        self._jaw_w = jaw[self._jaw_ids]
        self._lip_w = lip[self._jaw_ids]
        # the hinge: an x axis through the condyles, in front of the ears
        self._hinge = np.array([0.0, 6.0, -8.0])

    def _build_puff(self) -> None:
        x, y, z = self._x, self._y, self._z
        fall = np.zeros(x.size)
        for s in (-1.0, 1.0):
            fall = np.maximum(fall, gauss2(x, y, s * 42.0, self._my - 6.0, 19.0, 20.0))
        fall *= smoothstep(-25.0, -55.0, z) * (1.0 - np.exp(-(((np.abs(x) - 0.0) / 22.0) ** 4)))
        keep = np.flatnonzero(fall > 1e-3)
        self._puff_ids = self._skin[keep]
        self._puff_xy = np.stack([np.abs(x[keep]) - 42.0, y[keep] - (self._my - 6.0)], -1)
        self._puff_base = fall[keep]
        nrm = _vertex_normals(self.neutral, self.mesh.faces)
        self._puff_n = nrm[self._puff_ids]

    # ------------------------------------------------------------------ plans

    def _controls(self, w: F64) -> F64:
        """The coefficient of every column of the field matrix for weights ``w``."""
        out = np.empty(len(self._fields) + 2 * len(self._turns))
        for k, f in enumerate(self._fields):
            out[k] = f.act(w)
        base = len(self._fields)
        for k, t in enumerate(self._turns):
            a = t.act(w)
            out[base + 2 * k] = math.cos(a) - 1.0
            out[base + 2 * k + 1] = math.sin(a)
        return out

    def _plan(self, ids: I64 | None) -> _Plan:
        """What a shape evaluation over the vertices ``ids`` (None: all) needs: the field
        matrix's rows for them, and where the puff, jaw, contact and eye vertices are."""
        from scipy import sparse

        n_all = self.neutral.shape[0]
        if ids is None:
            ids = np.arange(n_all)
        # the contact needs the seams whatever is asked for
        work = np.unique(np.concatenate([ids, self._seam_u, self._seam_l]))
        pos = -np.ones(n_all, np.int64)
        pos[work] = np.arange(work.size)
        rows, cols, vals = [], [], []
        col = 0
        for f in self._fields:
            at = pos[f.ids]
            keep = at >= 0
            for c in range(3):
                rows.append(3 * at[keep] + c)
                cols.append(np.full(int(keep.sum()), col))
                vals.append(f.vectors[keep, c])
            col += 1
        for t in self._turns:
            at = pos[t.ids]
            keep = at >= 0
            for vecs in (t.perp, t.cross):
                for c in range(3):
                    rows.append(3 * at[keep] + c)
                    cols.append(np.full(int(keep.sum()), col))
                    vals.append(vecs[keep, c])
                col += 1
        mat = sparse.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(3 * work.size, col),
        )

        def local(g: I64) -> tuple[I64, I64]:
            at = pos[g]
            keep = np.flatnonzero(at >= 0)
            return at[keep], keep

        puff_at, puff_k = local(self._puff_ids)
        jaw_at, jaw_k = local(self._jaw_ids)
        tongue_at, _ = local(self._tongue)
        con_at, con_k = local(self._contact_ids)
        eyes_at = []
        for left, c, eb, lu, ll in self._eye_parts:
            e = [local(np.arange(sl.start, sl.stop)) for sl in (eb, lu, ll)]
            eyes_at.append((left, c, e))
        out_at = pos[ids]
        return _Plan(work, mat, out_at, puff_at, puff_k, jaw_at, jaw_k, tongue_at,
                     con_at, con_k, pos[self._seam_u], pos[self._seam_l], eyes_at)  # fmt: skip

    # ------------------------------------------------------------------ per frame

    def shape(self, weights: npt.ArrayLike, ids: I64 | None = None) -> F64:
        """Vertices (V, 3), head frame, mm, for 52 weights (used as given, clipped to
        [0, 1] where a joint has a range); with ``ids``, only those vertices (same values,
        less work: the truth sidecar's landmarks).

        Raises:
            ConfigError: not 52 weights.
        """
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.size != N_BLENDSHAPES:
            raise ConfigError(
                f"expected 52 blendshape weights, got {w.size}", hint="Use fitting.arkit order."
            )
        key = None if ids is None else np.asarray(ids, np.int64).tobytes()
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plan(None if ids is None else np.asarray(ids, np.int64))
            self._plans[key] = plan
        p = self.neutral.copy() if ids is None else self.neutral[plan.work]
        p += (plan.matrix @ self._controls(w)).reshape(-1, 3)
        self._puff(p, w, plan)
        self._tongue_out(p, w, plan)
        self._jaw(p, w, plan)
        self._contact(p, plan)
        self._eyes(p, w, plan)
        return p if ids is None else p[plan.out_at]

    def _puff(self, p: F64, w: F64, plan: _Plan) -> None:
        c = float(np.clip(w[INDEX["cheekPuff"]], 0.0, 1.0))
        if c <= 0.0 or plan.puff_at.size == 0:
            return
        k = plan.puff_k
        spread = 1.0 + 0.3 * c  # the bulge's footprint widens as it fills
        xy = self._puff_xy[k]
        r2 = (xy[:, 0] / (19.0 * spread)) ** 2 + (xy[:, 1] / (20.0 * spread)) ** 2
        base = self._puff_base[k] ** (1.0 / spread**2)
        h = PUFF_MM * c ** (2.0 / 3.0) * np.maximum(base, np.exp(-r2) * self._puff_base[k] ** 0.25)
        p[plan.puff_at] += h[:, None] * self._puff_n[k]

    def _tongue_out(self, p: F64, w: F64, plan: _Plan) -> None:
        t = float(np.clip(w[INDEX["tongueOut"]], 0.0, 1.0))
        if t <= 0.0 or plan.tongue_at.size == 0:
            return
        q = p[plan.tongue_at] - self._tongue_centre
        q[:, 2] *= 1.0 + 0.4 * t  # it stretches as it comes out
        q[:, 0] *= 1.0 - 0.15 * t
        p[plan.tongue_at] = self._tongue_centre + q + np.array([0.0, 2.0 * t, -TONGUE_OUT_MM * t])

    def _jaw(self, p: F64, w: F64, plan: _Plan) -> None:
        jo = float(np.clip(w[INDEX["jawOpen"]], 0.0, 1.0))
        jo = min(1.0, jo + 0.25 * float(np.clip(w[INDEX["tongueOut"]], 0.0, 1.0)) * (1.0 - jo))
        mc = float(np.clip(w[INDEX["mouthClose"]], 0.0, 1.0))
        side = float(
            np.clip(w[INDEX["jawLeft"]], 0.0, 1.0) - np.clip(w[INDEX["jawRight"]], 0.0, 1.0)
        )
        fwd = float(np.clip(w[INDEX["jawForward"]], 0.0, 1.0))
        if (jo == 0.0 and side == 0.0 and fwd == 0.0) or plan.jaw_at.size == 0:
            return
        theta = math.radians(JAW_OPEN_DEG) * jo
        glide = CONDYLE_SLIDE_MM * float(smoothstep(0.2, 1.0, jo))
        slide = glide * np.array([0.0, 0.35, -0.94])
        close = math.radians(JAW_OPEN_DEG) * min(mc, jo)
        close_slide = (
            CONDYLE_SLIDE_MM
            * float(smoothstep(0.2, 1.0, min(mc, jo)))
            * np.array([0.0, 0.35, -0.94])
        )
        at, k = plan.jaw_at, plan.jaw_k
        jw, lw = self._jaw_w[k], self._lip_w[k]
        ang = jw * theta - lw * close
        q = p[at] - self._hinge
        # yaw for jawLeft/Right, about a vertical axis behind the hinge
        yaw = jw * math.radians(JAW_SIDE_DEG) * side
        cy, sy = np.cos(yaw), np.sin(yaw)
        qx = cy * q[:, 0] + sy * (q[:, 2] - 30.0)
        qz = -sy * q[:, 0] + cy * (q[:, 2] - 30.0) + 30.0
        c, s = np.cos(ang), np.sin(ang)
        out = np.empty_like(q)
        out[:, 0] = qx
        out[:, 1] = c * q[:, 1] - s * qz
        out[:, 2] = s * q[:, 1] + c * qz
        move = jw[:, None] * (slide + np.array([JAW_SIDE_MM * side, 0.0, -JAW_FORWARD_MM * fwd]))
        move -= lw[:, None] * close_slide
        p[at] = out + self._hinge + move

    def _contact(self, p: F64, plan: _Plan) -> None:
        """Push the lips apart where the lower would pass above the upper."""
        pen = p[plan.seam_u_at, 1] - p[plan.seam_l_at, 1]
        if not np.any(pen > 0.0):
            return
        pen = np.clip(pen, 0.0, None)
        k = plan.con_k
        shift = 0.5 * pen[self._contact_col[k]] * self._contact_fall[k] * self._contact_side[k]
        p[plan.con_at, 1] += shift

    def _eyes(self, p: F64, w: F64, plan: _Plan) -> None:
        idn = self.mesh.identity
        ball = self.mesh.eyeball_local.vertices
        for left, c, ((eb_at, eb_k), (lu_at, lu_k), (ll_at, ll_k)) in plan.eyes_at:
            yaw, pitch = eyes.gaze_angles(w, left)
            if (yaw or pitch) and eb_at.size:
                p[eb_at] = ball[eb_k] @ eyes.gaze_rotation(yaw, pitch).T + c
            if lu_at.size or ll_at.size:
                gain = idn.asymmetry.blink_gain_left if left else idn.asymmetry.blink_gain_right
                state = eyes.lid_state(w, left, idn.eye_opening, gain)
                if lu_at.size:
                    p[lu_at] = eyes.lid_vertices(state, True, left)[lu_k] + c
                if ll_at.size:
                    p[ll_at] = eyes.lid_vertices(state, False, left)[ll_k] + c


@dataclass
class _Plan:
    work: I64
    matrix: Any
    out_at: I64
    puff_at: I64
    puff_k: I64
    jaw_at: I64
    jaw_k: I64
    tongue_at: I64
    con_at: I64
    con_k: I64
    seam_u_at: I64
    seam_l_at: I64
    eyes_at: list[Any]


def _vertex_normals(v: F64, f: I64) -> F64:
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
