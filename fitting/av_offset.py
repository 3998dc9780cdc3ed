"""The A/V offset of a take, measured from physics: how late the sound is against the lips.

Every /p/ and /b/ is a clapperboard. The lips seal, air pressure builds behind them, and at
the instant they part the pressure is released as a burst: a sharp, broadband onset right
after the silence of the closure. The sound of that burst reaches a microphone d metres away
d / 343 m/s later (1.2 ms at 40 cm), and nothing else stands between the two events. So the
offset is read from pairs of events, with no lip-lead constant anywhere:

1. **Lip releases** (:func:`lip_releases`), from the labels: the lip gap ``jawOpen -
   mouthClose`` at each labelled RGB frame's host time; the lips are closed at a gap of at
   most ``closed_gap`` (0.02, the rig's convention: ``mouthClose`` closes the lips over an
   open jaw, and they touch when it equals ``jawOpen``). A release is a closed frame followed
   by an open one, after a closure (closed frames covering ``min_closed_ms``: a stop's
   closure lasts 50-150 ms, a brush of the lips less; and at most ``max_closed_ms``: lips
   closed longer are at rest, and part before a vowel, not at a burst) and when the gap goes
   on to open properly (``open_gap`` within ``open_within_ms``). Its instant lies between
   those two frames.
2. **Burst onsets** (:func:`burst_onsets`), from the audio: high-passed energy (causal
   Butterworth: a zero-phase filter rings ahead of an onset) in 1 ms hops; a silence of at
   least ``min_silence_ms`` within ``silence_above_floor_db`` of the take's noise floor (its
   5th percentile; a synthesiser's or a room's closure is rarely digital silence), unvoiced
   (energy under ``lowpass_hz`` at least ``-max_closure_voicing_db`` under the take's loud
   speech: an /m/'s murmur goes on through its closure, and a nasal release is no pressure
   release; a voiced /b/'s voice bar is quieter, and sealed lips let out nothing above
   ``highpass_hz``, so the onset that leaves it is its release), left by energy ``rise_db``
   over the floor and ``jump_db`` over the silence's own last 10 ms within ``rise_ms``. The
   onset is the first sample where a 1 ms trailing mean of the power rises 6 dB over that
   silence. Host time from the take's audio clock model, sample by sample.
3. **Pairing** (:func:`pair_offset`): each release and each burst up to ``max_late_ms`` later
   (or ``max_early_ms`` earlier) give an interval of offsets consistent with the pair,
   ``[burst - first open frame, burst - last closed frame]``, one frame wide. The offsets
   the most releases agree on (intervals widened by ``tolerance_ms`` for the labels' own
   jitter) are kept; spurious pairs (a /t k/ burst near a release, a release from rest
   before a vowel) scatter and do not agree. Each release keeps the burst nearest them. The
   reading must stand out: at least ``min_pairs`` agree, and at least ``min_margin`` more
   than on any rival offset (one interval width away or more); three pairs against two
   elsewhere is chance, not a reading ("ambiguous").
4. **Sub-frame reading** (:func:`_pooled_bracket_ms`): the frames around every paired
   release, placed on time since their own burst, are pooled; since the frames fall at a
   different phase against each burst, together they sample one opening densely. The split
   into closed frames before and open ones after (fewest on the wrong side) leaves a stretch
   between the last closed and the first open frame where the lips parted: the reading is
   its middle, kept inside the agreed offsets of step 3, and its half-width
   (``bracket_ms``) is the reading's worst error if the frames are right. A reading is
   reliable only when that is at most ``max_bracket_ms`` (5 ms, the issue's bound) and the
   bootstrap std at most ``max_uncertainty_ms``: three pairs at 60 fps, or four at 30 fps,
   whose frames fall at much the same phase do not place the release within 5 ms.
5. **Sealed lips** (:func:`sealed_lips`): with no events at all, for each trial offset, how
   much loud sound above ``highpass_hz`` the audio carries while the lips are sealed
   (closed in two successive frames), 0 at the least and 1 at a random offset's. Sealed lips
   let no such sound out, but the dip is broad (the lips close ahead of their sound), so it
   only rules out: an offset scoring ``sealed_max`` (0.5) or more is no rival in step 3 and
   no reading ("sealed lips disagree"). It does not catch a reading a few tens of ms off.

**Why not each release's interpolated crossing.** A frame is 16.7 ms at 60 fps and 33 ms at
30 fps, and an opening of the lips takes about as long. Linearly interpolating each release's
crossing between its own two frames is biased early by the opening's curvature: on
raised-cosine openings of 20-60 ms at random frame phases, the median per-release error was
-4 ms at 60 fps and -11 ms at 30 fps. Interpolating the pooled frames' isotonic fit (the
reading before 22 December) is biased the same way when the lips open fast (the sim's go
from 0 to 0.05 within 2 ms of the release): the sound read 4-8 ms late at 30 fps. The split
is unbiased on either: on the unit tests' synthetic takes (12 per rate, 40 ms late) mean
-0.4 / +0.6 ms, std 0.7 / 3.1 ms at 60 / 30 fps, and the three 30 fps takes off by 4.5-6.8
ms are the ones whose stretch is over +-5 ms wide (refused). The uncertainty reported is the
std of the reading over a bootstrap of the pairs; the spread is the robust std of the pairs'
own interval midpoints (about frame / sqrt(12) for perfectly consistent pairs).

What is reported is ``audio_late_ms``: positive when the sound comes later than the lips
(e.g. microphone or ADC latency), negative when early. The production budget (EBU R37 /
ITU-R BT.1359): audio at most 5 ms early and 15 ms late.

A second, labelled estimate stays: the cross-correlation of the lip opening with the log
speech envelope (:func:`envelope_lag`). It measures the lips' natural lead over their sound
plus the latency, which cannot be told apart without knowing the speaker's lead, so it is
reported as a lag (``envelope_lag_ms``), never as the offset.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

BUDGET_EARLY_MS = 5.0
BUDGET_LATE_MS = 15.0
SPEED_OF_SOUND_M_S = 343.0
METHOD = "bilabial releases (lips parting in the labels vs burst onsets in the audio)"
GRID_HZ = 100.0  # the cross-correlation's common grid
ENVELOPE_FLOOR = 1e-3  # of the envelope's peak (-60 dB): the log envelope's floor


@dataclass(frozen=True)
class AvOffsetConfig:
    """How releases, bursts and their pairing are found (see the module docstring).

    ``mic_distance_m``: the microphone's distance from the mouth; its sound travel time is
    taken off, so the reading is the recording chain's own lateness (0: report it with the
    travel time in, 1.2 ms at 40 cm).

    ``sealed_max``: an offset at which the lips would be sealed over loud sound at least this
    fraction of the way from the least such sound (0) to a random offset's (1, the median over
    the offsets searched) is neither a reading nor a rival (:func:`sealed_lips`).
    """

    closed_gap: float = 0.02
    open_gap: float = 0.06
    open_within_ms: float = 120.0
    min_closed_ms: float = 30.0
    max_closed_ms: float = 300.0
    highpass_hz: float = 1000.0
    min_silence_ms: float = 15.0
    silence_above_floor_db: float = 18.0
    rise_db: float = 17.0
    jump_db: float = 12.0
    rise_ms: float = 3.0
    lowpass_hz: float = 400.0
    max_closure_voicing_db: float = -12.0
    max_late_ms: float = 300.0
    max_early_ms: float = 100.0
    tolerance_ms: float = 2.0
    min_pairs: int = 3
    min_margin: int = 2
    max_uncertainty_ms: float = 4.0
    max_bracket_ms: float = 5.0
    sealed_max: float = 0.5
    bootstrap: int = 200
    mic_distance_m: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.closed_gap < self.open_gap:
            raise ValueError("need 0 <= closed_gap < open_gap")
        if min(self.highpass_hz, self.min_silence_ms, self.rise_ms, self.rise_db,
               self.jump_db) <= 0:  # fmt: skip
            raise ValueError("highpass_hz, min_silence_ms, rise_ms, rise_db and jump_db must be "
                             "positive")  # fmt: skip
        if self.max_late_ms <= 0 or self.max_early_ms < 0 or self.tolerance_ms < 0:
            raise ValueError("max_late_ms must be positive, max_early_ms, tolerance_ms >= 0")
        if self.min_pairs < 1 or self.bootstrap < 10:
            raise ValueError("min_pairs must be >= 1 and bootstrap >= 10")
        if not 0.0 <= self.mic_distance_m <= 10.0:
            raise ValueError("mic_distance_m must be within 0..10 m")
        if self.sealed_max <= 0:
            raise ValueError("sealed_max must be positive (0.5: half of a random offset's)")


@dataclass(frozen=True)
class Releases:
    """Lip releases: each lies after ``after_ns`` (last closed frame, index ``after_index``
    into the frames) and by ``by_ns`` (the first open frame), host ns; with the frames' own
    times and gaps, for the pooled crossing."""

    after_ns: F64
    by_ns: F64
    after_index: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    frame_t_ns: F64 = field(default_factory=lambda: np.zeros(0))
    frame_gap: F64 = field(default_factory=lambda: np.zeros(0))

    def __len__(self) -> int:
        return len(self.after_ns)


@dataclass(frozen=True)
class AvOffset:
    """Result of the check (times in ms). ``audio_late_ms`` is NaN when not measurable."""

    audio_late_ms: float  # + = sound late against the lips
    uncertainty_ms: float  # std of the estimate (bootstrap over the pairs)
    spread_ms: float  # robust std of the pairs' own interval midpoints
    n_pairs: int  # releases paired with a burst at the estimate
    n_releases: int
    n_bursts: int
    within_budget: bool
    reliable: bool  # measured, uncertainty at most max_uncertainty_ms, bracket max_bracket_ms
    measured: bool = False  # min_pairs agree, min_margin more than on any rival offset
    method: str = METHOD
    envelope_lag_ms: float = float("nan")  # second estimate: lip lead + latency (xcorr)
    envelope_correlation: float = 0.0
    note: str = ""
    pairs: tuple[tuple[int, int, int], ...] = field(default=())  # (after, by, burst) host ns
    bracket_ms: float = float("nan")  # half-width of the pooled stretch the release lies in
    sealed_score: float = float("nan")  # loud sound while the lips are sealed at the reading

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["pairs"] = [list(p) for p in self.pairs]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AvOffset:
        """From :meth:`as_dict` (the labels metadata); unknown keys ignored.

        Raises:
            ValueError: ``d`` is not an A/V offset record (e.g. from an older avrig).
        """
        if "n_pairs" not in d or "audio_late_ms" not in d:
            raise ValueError("not an A/V offset record of this avrig (relabel with --force)")
        kw = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        kw["pairs"] = tuple(tuple(int(x) for x in p) for p in d.get("pairs", ()))
        return cls(**kw)

    @property
    def outside_budget(self) -> bool:
        """Measured, and the reading is outside the budget: what fails ``avrig label``."""
        return self.measured and not self.within_budget

    def warning(self) -> str | None:
        """A line for the operator when the take is outside the budget, its reading is
        uncertain, or it cannot be measured."""
        if not self.measured:
            return f"A/V offset not measurable ({self.note})"
        if self.within_budget:
            return None if self.reliable else f"A/V offset uncertain ({self.note})"
        side = "late" if self.audio_late_ms > 0 else "early"
        return (
            f"audio {abs(self.audio_late_ms):.1f} ms {side}: outside the production budget "
            f"(-{BUDGET_EARLY_MS:.0f}/+{BUDGET_LATE_MS:.0f} ms, EBU R37)"
            + ("" if self.reliable else f"; uncertain ({self.note})")
        )

    def summary(self) -> str:
        """One line: the reading, its uncertainty and what it rests on."""
        if not np.isfinite(self.audio_late_ms):
            return f"A/V: not measured ({self.note})"
        lag = (f", envelope lag {self.envelope_lag_ms:.0f} ms" if np.isfinite(self.envelope_lag_ms)
               else "")  # fmt: skip
        return (f"A/V: audio {self.audio_late_ms:+.1f} +- {self.uncertainty_ms:.1f} ms late "
                f"({self.n_pairs} of {self.n_releases} lip releases paired with a burst, "
                f"spread {self.spread_ms:.1f} ms{lag})")  # fmt: skip


# ---- 1. lip releases (labels) ---------------------------------------------------------------


def lip_gap(blendshapes: npt.ArrayLike) -> F64:
    """``jawOpen - mouthClose`` per row of ``(N, 52)`` ARKit weights: 0 when the lips touch."""
    from fitting.arkit import INDEX

    w = np.asarray(blendshapes, dtype=np.float64)
    return w[:, INDEX["jawOpen"]] - w[:, INDEX["mouthClose"]]


def lip_releases(t_ns: npt.ArrayLike, gap: npt.ArrayLike, cfg: AvOffsetConfig) -> Releases:
    """Where the lips part: closed frames (gap at most ``closed_gap``) covering at least
    ``min_closed_ms``, then one above it, the gap reaching ``open_gap`` within
    ``open_within_ms``. Frames must be in time order; a
    step longer than 1.6 frame periods (a dropped or untrusted frame) is not a pair."""
    t = np.asarray(t_ns, dtype=np.float64)
    g = np.asarray(gap, dtype=np.float64)
    if len(t) < 3:
        return Releases(np.zeros(0), np.zeros(0))
    period = float(np.median(np.diff(t)))
    closed = g <= cfg.closed_gap
    cand = np.nonzero(closed[:-1] & ~closed[1:] & (np.diff(t) < 1.6 * period))[0]
    steps_ok = np.concatenate([np.diff(t) < 1.6 * period, [False]])
    after, by, index = [], [], []
    for i in cand:
        first = i  # a closure, not a touch: closed frames covering min_closed_ms
        while first > 0 and closed[first - 1] and steps_ok[first - 1]:
            first -= 1
        if not cfg.min_closed_ms * 1e6 <= t[i] - t[first] + period <= cfg.max_closed_ms * 1e6:
            continue
        k = i + 1  # the opening must go on, frame after frame, to open_gap
        horizon = t[i + 1] + cfg.open_within_ms * 1e6
        while g[k] < cfg.open_gap and steps_ok[k] and t[k + 1] <= horizon:
            k += 1
        if g[k] >= cfg.open_gap:
            after.append(t[i])
            by.append(t[i + 1])
            index.append(i)
    return Releases(np.array(after), np.array(by), np.array(index, np.int64), t, g)


# ---- 2. burst onsets (audio) ----------------------------------------------------------------


def _filtered(x: F64, rate_hz: float, cutoff_hz: float, btype: str = "highpass") -> F64:
    from scipy.signal import butter, sosfilt

    sos = butter(4, min(cutoff_hz, 0.45 * rate_hz), btype=btype, fs=rate_hz, output="sos")
    # causal: a zero-phase (forward-backward) filter rings before an onset and reads it early
    return np.asarray(sosfilt(sos, x), dtype=np.float64)


def burst_onsets(
    samples: npt.ArrayLike, rate_hz: float, cfg: AvOffsetConfig
) -> npt.NDArray[np.int64]:
    """Sample indices of sharp broadband onsets after a silence (see the module docstring)."""
    x = np.asarray(samples, dtype=np.float64)
    hop = max(1, round(rate_hz / 1000.0))  # 1 ms
    n = len(x) // hop
    if n < 50:
        return np.zeros(0, dtype=np.int64)
    y = _filtered(x, rate_hz, cfg.highpass_hz)
    p = y * y
    e_db = 10.0 * np.log10(p[: n * hop].reshape(n, hop).mean(axis=1) + 1e-12)
    # voicing under 400 Hz: a nasal's murmur (or a vowel) goes on through its "silence"
    lo = _filtered(x, rate_hz, cfg.lowpass_hz, "lowpass")
    lo_pw = (lo[: n * hop] ** 2).reshape(n, hop).mean(axis=1) + 1e-12
    voiced_db = float(10.0 * np.log10(np.percentile(lo_pw, 95))) + cfg.max_closure_voicing_db
    floor_db = float(np.percentile(e_db, 5))
    quiet = e_db < floor_db + cfg.silence_above_floor_db
    min_sil = max(1, round(cfg.min_silence_ms))
    rise = max(1, round(cfg.rise_ms))
    # hops that leave a silence of at least min_sil hops
    runs = np.convolve(quiet.astype(np.int64), np.ones(min_sil, dtype=np.int64), "full")[:n]
    leaving = np.nonzero(~quiet[1:] & (runs[:-1] >= min_sil))[0] + 1
    # 1 ms trailing mean: it rises at the first loud sample (a centred one, 0.5 ms early)
    smooth = np.convolve(p, np.ones(hop) / hop, "full")[: len(p)]
    pw = p[: n * hop].reshape(n, hop).mean(axis=1) + 1e-12
    out = []
    for k in leaving:
        if k + rise > n or k < min_sil:
            continue
        # the silence's own level (its last 10 ms): a burst jumps well above it at once
        local_db = float(10.0 * np.log10(pw[max(0, k - 10) : k].mean()))
        peak = e_db[k : k + rise].max()
        if peak < max(floor_db + cfg.rise_db, local_db + cfg.jump_db):
            continue
        if 10.0 * np.log10(lo_pw[k - min_sil : k].mean()) > voiced_db:
            continue
        # the onset: where the sample-level power first rises 6 dB over the silence's level
        lo = (k - 1) * hop
        above = np.nonzero(smooth[lo : (k + rise) * hop] >= 10.0 ** ((local_db + 6.0) / 10.0))[0]
        out.append(lo + (int(above[0]) if len(above) else hop))
    return np.array(out, dtype=np.int64)


# ---- 2b. sealed lips (labels and audio, no events) --------------------------------------------


@dataclass(frozen=True)
class SealedLips:
    """For each trial offset (ms, sound late against the lips), how much loud sound above
    ``highpass_hz`` the audio would carry while the lips are sealed: 0 at the offset with
    the least, 1 at the median offset (a random one). Sealed lips let no sound out of the
    mouth but a voice bar's or a nasal's hum, under 1 kHz; so at the true offset the lips'
    closures fall on the audio's quiet closures, and at an offset a chance rival of the
    pairs agrees on, they fall on vowels and fricatives. The dip is broad (the lips close
    early, ahead of their sound; about 0.3 at 20-30 ms from the truth on the sim): it rules
    out offsets, it does not read one."""

    offset_ms: F64
    score: F64

    def at(self, offset_ms: npt.ArrayLike) -> F64:
        return np.asarray(np.interp(offset_ms, self.offset_ms, self.score), dtype=np.float64)


def _loud_hops(x: F64, rate_hz: float, cfg: AvOffsetConfig) -> npt.NDArray[np.bool_]:
    """1 ms hops whose energy above ``highpass_hz`` is not a closure's (``burst_onsets``'
    silence: within ``silence_above_floor_db`` of the take's 5th percentile)."""
    hop = max(1, round(rate_hz / 1000.0))
    n = len(x) // hop
    y = _filtered(x, rate_hz, cfg.highpass_hz)
    e_db = 10.0 * np.log10((y[: n * hop] ** 2).reshape(n, hop).mean(axis=1) + 1e-12)
    return np.asarray(e_db >= np.percentile(e_db, 5) + cfg.silence_above_floor_db)


def sealed_lips(
    frame_t_ns: npt.ArrayLike, gap: npt.ArrayLike, samples: npt.ArrayLike,
    sample_t_ns: npt.ArrayLike, rate_hz: float, cfg: AvOffsetConfig,
) -> SealedLips | None:  # fmt: skip
    """:class:`SealedLips` on a 1 ms grid of host time over ``-max_early_ms..max_late_ms``
    (the sound's travel time taken off); None under 1 s of sealed lips or of audio."""
    t = np.asarray(frame_t_ns, dtype=np.float64)
    x = np.asarray(samples, dtype=np.float64)
    hop = max(1, round(rate_hz / 1000.0))
    n = len(x) // hop
    if len(t) < 3 or n < 1000:
        return None
    loud = _loud_hops(x, rate_hz, cfg)
    hop_t = np.asarray(sample_t_ns, dtype=np.float64)[: n * hop : hop]
    t0 = min(t[0], hop_t[0])
    ms = lambda v: np.round((v - t0) / 1e6).astype(np.int64)  # noqa: E731
    size = int(max(ms(t[-1]), ms(hop_t[-1]))) + 1
    heard, loud_ms = np.zeros(size), np.zeros(size)
    heard[ms(hop_t)], loud_ms[ms(hop_t)] = 1.0, loud
    # sealed between two sealed frames: a frame next to an open one leaves the instant the
    # lips met or parted anywhere within a frame (at 30 fps, 17 ms either way on average)
    closed = np.asarray(gap, dtype=np.float64) <= cfg.closed_gap
    both = closed[:-1] & closed[1:] & (np.diff(t) < 1.6 * float(np.median(np.diff(t))))
    grid = t0 + np.arange(size) * 1e6
    i = np.searchsorted(t, grid, "right") - 1
    ok = (i >= 0) & (i < len(t) - 1)
    sealed = np.zeros(size)
    sealed[ok] = both[i[ok]]
    if sealed.sum() < 1000:
        return None
    offs = np.arange(-int(cfg.max_early_ms), int(cfg.max_late_ms) + 1)
    frac = np.empty(len(offs))
    for j, o in enumerate(offs):  # the sound made at lip time u is heard at u + o
        lips, at = (
            (sealed[: size - o], slice(o, None)) if o >= 0 else (sealed[-o:], slice(0, size + o))
        )
        frac[j] = np.dot(lips, loud_ms[at]) / max(np.dot(lips, heard[at]), 1.0)
    lo, mid = float(frac.min()), float(np.median(frac))
    if mid <= lo:
        return None
    travel_ms = cfg.mic_distance_m / SPEED_OF_SOUND_M_S * 1e3
    return SealedLips(offs - travel_ms, (frac - lo) / (mid - lo))


# ---- 3. pairing -----------------------------------------------------------------------------


def _agreement(
    lo_ms: F64, hi_ms: F64, owner: npt.NDArray[np.int64], step_ms: float
) -> tuple[F64, npt.NDArray[np.int64]]:
    """On a grid of offsets (ms, ``step_ms`` apart): how many owners' intervals hold each
    (each owner counted once)."""
    grid = np.arange(lo_ms.min(), hi_ms.max() + step_ms, step_ms)
    inside = (grid[None, :] >= lo_ms[:, None]) & (grid[None, :] <= hi_ms[:, None])
    per_owner = np.zeros((int(owner.max()) + 1, len(grid)), dtype=bool)
    np.logical_or.at(per_owner, owner, inside)
    return grid, per_owner.sum(axis=0)


def _agreed_run(
    lo_ms: F64, hi_ms: F64, owner: npt.NDArray[np.int64], step_ms: float
) -> tuple[float, float]:
    """The offsets inside the most owners' intervals (each owner counted once): the widest
    such run, (first, last)."""
    grid, count = _agreement(lo_ms, hi_ms, owner, step_ms)
    best = count == count.max()
    edges = np.diff(np.concatenate([[0], best.astype(np.int8), [0]]))
    starts, stops = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    w = int(np.argmax(stops - starts))
    return float(grid[starts[w]]), float(grid[stops[w] - 1])


def _runner_up(
    lo_ms: F64, hi_ms: F64, owner: npt.NDArray[np.int64], around_ms: tuple[float, float],
    apart_ms: float, sealed: SealedLips | None = None, sealed_max: float = np.inf,
) -> int:  # fmt: skip
    """The most owners that agree on an offset at least ``apart_ms`` from the agreed run
    ``around_ms``, and not ruled out by the sealed lips: a rival reading (0 when none)."""
    grid, count = _agreement(lo_ms, hi_ms, owner, 0.25)
    far = (grid < around_ms[0] - apart_ms) | (grid > around_ms[1] + apart_ms)
    if sealed is not None:
        far &= sealed.at(grid) < sealed_max
    return int(count[far].max()) if far.any() else 0


def _pooled_bracket_ms(u_ms: F64, gap: F64, closed_gap: float) -> tuple[float, float]:
    """Where the pooled lip gap of all pairs, on time since each pair's burst (ms), leaves
    ``closed_gap``: the split of the pooled frames into closed ones before and open ones
    after with the fewest frames on the wrong side (the labels' noise); of such splits, the
    one with the widest empty stretch between its two frames. The frames fall at a
    different phase against each burst, so together they bound the release far closer than
    one frame. Interpolating the gap between the last closed frame and the first open one
    instead reads the lips early whenever they open fast (the sim's go from 0 to 0.05 in the
    first 2 ms), the more so the sparser the frames: +4..+8 ms at 30 fps. Returns the
    stretch (last closed, first open frame); (NaN, NaN) without closed and open frames."""
    o = np.argsort(u_ms, kind="stable")
    u, is_open = u_ms[o], gap[o] > closed_gap
    if is_open.all() or not is_open.any():
        return float("nan"), float("nan")
    # wrong[j]: frames on the wrong side when the split falls just before frame j
    wrong = np.concatenate([[0], np.cumsum(is_open)]) + np.concatenate(
        [np.cumsum((~is_open)[::-1])[::-1], [0]]
    )
    best = np.nonzero(wrong == wrong.min())[0]
    best = best[(best > 0) & (best < len(u))]
    if len(best) == 0:
        return float("nan"), float("nan")
    j = int(best[np.argmax(u[best] - u[best - 1])])
    return float(u[j - 1]), float(u[j])


def _pooled_crossing_ms(u_ms: F64, gap: F64, closed_gap: float) -> float:
    """The middle of :func:`_pooled_bracket_ms`' stretch: where the lips part."""
    return float(np.mean(_pooled_bracket_ms(u_ms, gap, closed_gap)))


def pair_offset(
    releases: Releases,
    bursts_ns: npt.ArrayLike,
    cfg: AvOffsetConfig,
    seed: int = 0,
    sealed: SealedLips | None = None,
) -> AvOffset:
    """Pair lip releases with burst onsets and read the offset (see the module docstring);
    with ``sealed``, an offset it rules out is no rival, and a reading it rules out is none."""
    b = np.sort(np.asarray(bursts_ns, dtype=np.float64))
    nr, nb = len(releases), len(b)

    def unmeasured(note: str) -> AvOffset:
        return AvOffset(float("nan"), float("nan"), float("nan"), 0, nr, nb, False, False,
                        note=note)  # fmt: skip

    if nr == 0:
        return unmeasured("no lip release in the labels (no /p b/, or lips not seen)")
    if nb == 0:
        return unmeasured("no burst onset in the audio (no /p b/, or too noisy)")
    travel_ms = cfg.mic_distance_m / SPEED_OF_SOUND_M_S * 1e3
    # candidate intervals: offset = burst - release, in [burst - by, burst - after]
    lo = (b[None, :] - releases.by_ns[:, None]) / 1e6 - travel_ms
    hi = (b[None, :] - releases.after_ns[:, None]) / 1e6 - travel_ms
    keep = (hi >= -cfg.max_early_ms) & (lo <= cfg.max_late_ms)
    r_idx, b_idx = np.nonzero(keep)
    if len(r_idx) == 0:
        return unmeasured(f"no burst within -{cfg.max_early_ms:.0f}..+{cfg.max_late_ms:.0f} ms "
                          "of a lip release")  # fmt: skip
    tol = cfg.tolerance_ms
    lo_c, hi_c = lo[r_idx, b_idx] - tol, hi[r_idx, b_idx] + tol
    run = _agreed_run(lo_c, hi_c, r_idx, 0.25)
    coarse = float(np.mean(run))
    rival = _runner_up(lo_c, hi_c, r_idx, run, float(np.median(hi_c - lo_c)), sealed,
                       cfg.sealed_max)  # fmt: skip
    # each release keeps the burst whose interval lies nearest the agreed offset
    dist = np.maximum(np.maximum(lo_c - coarse, coarse - hi_c), 0.0)
    chosen: dict[int, int] = {}
    for k in np.argsort(dist, kind="stable"):
        if dist[k] == 0.0 and int(r_idx[k]) not in chosen:
            chosen[int(r_idx[k])] = int(k)
    ks = np.array(sorted(chosen.values()), dtype=np.int64)
    n = len(ks)
    # the pooled frames around each pair's release, on time since its burst
    u_parts, g_parts = [], []
    t_f, g_f = releases.frame_t_ns, releases.frame_gap
    for k in ks:
        i = int(releases.after_index[r_idx[k]]) if len(releases.after_index) else -1
        sl = slice(max(0, i - 1), min(len(t_f), i + 3)) if i >= 0 else slice(0, 0)
        u_parts.append((t_f[sl] - b[b_idx[k]]) / 1e6 + travel_ms)
        g_parts.append(g_f[sl])

    def estimate(sel: npt.NDArray[np.int64]) -> tuple[float, float]:
        """The middle of the pooled frames' closed-to-open stretch, kept inside the offsets
        the most pairs' intervals agree on (their midpoint where the pooled frames do not
        split), and the half-width of what is left of that stretch."""
        first, last = _agreed_run(lo_c[ks][sel], hi_c[ks][sel], np.arange(len(sel)), 0.05)
        u = np.concatenate([u_parts[j] for j in sel])
        a, b = _pooled_bracket_ms(u, np.concatenate([g_parts[j] for j in sel]),
                                  cfg.closed_gap) if len(u) else (np.nan, np.nan)  # fmt: skip
        if not np.isfinite(a):
            return 0.5 * (first + last), 0.5 * (last - first)
        lo_ms, hi_ms = float(np.clip(-b, first, last)), float(np.clip(-a, first, last))
        return 0.5 * (lo_ms + hi_ms), 0.5 * (hi_ms - lo_ms)

    est, half = estimate(np.arange(n))
    rng = np.random.default_rng(seed)
    unc = float(np.std([estimate(rng.integers(0, n, n))[0] for _ in range(cfg.bootstrap)]))
    mids = 0.5 * (lo[r_idx[ks], b_idx[ks]] + hi[r_idx[ks], b_idx[ks]])
    spread = float(1.4826 * np.median(np.abs(mids - np.median(mids))))
    pairs = tuple(
        (int(releases.after_ns[r_idx[k]]), int(releases.by_ns[r_idx[k]]), int(b[b_idx[k]]))
        for k in ks
    )
    sealed_score = float(sealed.at(est)) if sealed is not None else float("nan")
    sealed_ok = not sealed_score >= cfg.sealed_max  # NaN (no check) passes
    measured = n >= cfg.min_pairs and n >= rival + cfg.min_margin and sealed_ok
    reliable = measured and unc <= cfg.max_uncertainty_ms and half <= cfg.max_bracket_ms
    note = "" if reliable else (
        f"only {n} release/burst pairs agree (need {cfg.min_pairs})" if n < cfg.min_pairs
        else f"sealed lips disagree: at {est:+.0f} ms the lips are sealed over loud sound "
        f"(score {sealed_score:.2f} >= {cfg.sealed_max:.2f})" if not sealed_ok
        else f"ambiguous: {n} pairs agree on {est:+.0f} ms, {rival} on another offset (need "
        f"{cfg.min_margin} fewer)" if n < rival + cfg.min_margin
        else f"pairs disagree: uncertainty {unc:.1f} ms > {cfg.max_uncertainty_ms:.0f} ms"
        if unc > cfg.max_uncertainty_ms
        else f"too few frame phases: the release lies within +-{half:.1f} ms (> "
        f"{cfg.max_bracket_ms:.0f} ms)"
    )  # fmt: skip
    within = bool(-BUDGET_EARLY_MS <= est <= BUDGET_LATE_MS)
    return AvOffset(est, unc, spread, n, nr, nb, within, bool(reliable), measured, note=note,
                    pairs=pairs, bracket_ms=half, sealed_score=sealed_score)  # fmt: skip


def estimate_av_offset(
    frame_t_ns: npt.ArrayLike,
    gap: npt.ArrayLike,
    samples: npt.ArrayLike,
    sample_t_ns: npt.ArrayLike,
    rate_hz: float,
    cfg: AvOffsetConfig | None = None,
) -> AvOffset:
    """The take's A/V offset from its labelled lip gap and its audio.

    Args:
        frame_t_ns, gap: host ns of the trusted labelled frames (in order) and their
            :func:`lip_gap`.
        samples, sample_t_ns: the take's audio (int16) on its sample timeline and the host
            ns of every sample (from the fitted audio clock model, gaps honoured).
        rate_hz: the audio's nominal rate (sets the 1 ms hop and the high-pass).
    """
    cfg = cfg or AvOffsetConfig()
    st = np.asarray(sample_t_ns, dtype=np.float64)
    rel = lip_releases(frame_t_ns, gap, cfg)
    onsets = burst_onsets(samples, rate_hz, cfg)
    sealed = sealed_lips(frame_t_ns, gap, samples, st, rate_hz, cfg)
    res = pair_offset(rel, st[onsets] if len(onsets) else np.zeros(0), cfg, sealed=sealed)
    mouth = np.maximum(np.asarray(gap, dtype=np.float64), 0.0)
    env_t, env = speech_envelope(np.asarray(samples), st, rate_hz)
    lag, corr = envelope_lag(np.asarray(frame_t_ns, dtype=np.float64), mouth, env_t, env)
    return _with_lag(res, lag, corr)


def _with_lag(res: AvOffset, lag: float, corr: float) -> AvOffset:
    from dataclasses import replace

    return replace(res, envelope_lag_ms=lag, envelope_correlation=corr)


# ---- the second estimate: cross-correlation with the speech envelope -------------------------


def speech_envelope(
    samples: npt.ArrayLike, first_sample_t_ns: F64, rate_hz: float
) -> tuple[F64, F64]:
    """RMS of 10 ms hops: (host ns of each hop's centre, RMS). ``first_sample_t_ns`` is the
    host time of every sample (from the clock model), so gaps and drift are honoured."""
    hop = max(1, round(rate_hz / 100.0))
    s = np.asarray(samples)
    n = len(s) // hop
    x = s[: n * hop].astype(np.float64).reshape(n, hop)
    rms = np.sqrt((x * x).mean(axis=1))
    t = np.asarray(first_sample_t_ns, dtype=np.float64)[: n * hop].reshape(n, hop).mean(axis=1)
    return t, rms


def _log_envelope(envelope: F64) -> F64:
    """The envelope in log units, floored 60 dB under its peak: on the linear RMS the loudest
    vowels dominate the correlation; on the log every syllable counts alike."""
    env = np.asarray(envelope, dtype=np.float64)
    peak = float(env.max()) if env.size else 0.0
    return np.log(env + max(peak, 1e-12) * ENVELOPE_FLOOR)


def _prep(t_ns: F64, y: F64, grid_ns: F64) -> F64:
    g = np.interp(grid_ns, t_ns, y)
    k = int(GRID_HZ)  # 1 s moving mean removed: only the syllable rhythm is left
    g = g - np.convolve(g, np.ones(k) / k, mode="same")
    sd = g.std()
    return g / sd if sd > 0 else g


def envelope_lag(
    mouth_t_ns: F64, mouth_open: F64, env_t_ns: F64, envelope: F64, max_lag_ms: float = 400.0
) -> tuple[float, float]:
    """Lag (ms) of the log speech envelope behind the lip opening at their cross-correlation
    peak (parabola-refined on a 100 Hz grid), and the peak correlation. The lag is the lips'
    natural lead plus the latency: a second look, not the offset. (NaN, 0) when under 3 s
    overlap or no clear peak."""
    if len(mouth_t_ns) < 50 or len(env_t_ns) < 50:
        return float("nan"), 0.0
    t0, t1 = max(mouth_t_ns[0], env_t_ns[0]), min(mouth_t_ns[-1], env_t_ns[-1])
    if t1 - t0 < 3e9:
        return float("nan"), 0.0
    grid = np.arange(t0, t1, 1e9 / GRID_HZ)
    a = _prep(mouth_t_ns, mouth_open, grid)
    b = _prep(env_t_ns, _log_envelope(envelope), grid)
    max_lag = int(max_lag_ms / 1000.0 * GRID_HZ)
    lags = np.arange(-max_lag, max_lag + 1)
    n = len(grid)
    cc = np.empty(len(lags))
    for i, lag in enumerate(lags):  # envelope shifted: b[t + lag] against a[t]
        x, y = (a[: n - lag], b[lag:]) if lag >= 0 else (a[-lag:], b[: n + lag])
        cc[i] = float(np.dot(x, y) / max(len(x), 1))
    k = int(np.argmax(cc))
    if not 0 < k < len(cc) - 1 or cc[k] <= 0.15:
        return float("nan"), float(cc[k])
    den = cc[k - 1] - 2 * cc[k] + cc[k + 1]
    frac = float(np.clip(0.5 * (cc[k - 1] - cc[k + 1]) / den, -0.5, 0.5)) if den < 0 else 0.0
    return float((lags[k] + frac) * 1000.0 / GRID_HZ), float(cc[k])
