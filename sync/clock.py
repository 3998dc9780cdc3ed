"""Clock models: a device's clock (or an audio stream's sample count) mapped to host time.

Every stream has its own clock. The host clock is ``time.monotonic_ns()``; a device clock
runs at its own rate (crystals are off by tens to hundreds of ppm) from its own origin. A
:class:`ClockModel` is the linear map between the two,

    t_host_ns = t_ref_host_ns + (tick - t_ref_tick) * ns_per_tick

where a *tick* is a device nanosecond for a camera (``ns_per_tick`` is then ``1 + drift``)
and a sample index for audio (``ns_per_tick`` is then the true sample period in host time,
``1e9 / rate_hz * (1 + drift)``): the audio timeline is its sample count, never the per-block
arrival stamps.

The fit follows LSL/pyxdf's reasoning, one-way: a message can never arrive before the
instant it describes, and transport latency is always positive, so the arrival stamps lie
*above* the true line and the lowest-latency readings are the ones to trust.
:class:`OnlineClockFit` keeps, per bucket of device time (250 ms by default), the reading
with the lowest ``arrival - device`` and the sums of the host stamps, and fits:

* without host stamps, a lower envelope through the bucket minima (a robust regression with
  a lower-quantile criterion) for the **drift**; arrivals alone cannot fix the **offset**
  below the transport latency's floor (one-way latency is unobservable without a round
  trip), so the offset is the envelope minus ``latency_floor_ns``;
* where the device or its SDK reports a host-clock stamp for the same instant (depthai's
  ``getTimestamp()``, kept on the host clock by depthai's own round-trip sync; PortAudio's
  ``inputBufferAdcTime``), those stamps are jittery but unbiased: a robust weighted
  least-squares line through the buckets' mean stamps gives drift and offset together (the
  least-variance line at the newest reading, where a wrong slope would hurt most).

Arithmetic: host and device times near 1e18 ns lose precision in float64, so points are
kept relative to the first reading of the epoch (floats of at most ~1e14 ns over days, sub-ns
exact) and :meth:`ClockModel.to_host` subtracts the integer reference before multiplying.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from capture.errors import ConfigError
from capture.messages import NS_PER_S

_YOUNG_BUCKETS = 120  # a fit over fewer buckets than this is refitted at every bucket close

TickUnit = Literal["ns", "sample"]
ClockSource = Literal["host_stamps", "arrival_envelope"]
EventKind = Literal["reset", "gap"]
Verdict = Literal["ok", "reset", "bad_timestamp"]


@dataclass(frozen=True, slots=True)
class ClockModel:
    """A fitted map from a stream's ticks (device ns or sample index) to host ns.

    Attributes:
        clock_id: the stream's clock (``Stamp.clock_id``).
        unit: ``"ns"`` for a device clock, ``"sample"`` for an audio sample count.
        t_ref_tick: the reference tick (an integer, so the subtraction is exact).
        t_ref_host_ns: host ns of the reference tick.
        ns_per_tick: host ns per tick: ``1 + drift`` for a device clock, the true sample
            period in host time for audio.
        nominal_ns_per_tick: what ``ns_per_tick`` would be with no drift (1, or 1e9/rate).
        fitted_at_host_ns: arrival time of the newest reading the fit used.
        n_points: readings in the fit's window.
        span_ns: device time the window covers.
        source: where the offset came from: the device's host stamps, or the arrival envelope.
        latency_p50_ns, latency_p99_ns: arrival minus model over the window (transport latency
            as the model sees it; both >= 0 up to the envelope's quantile).
        host_jitter_ns: robust spread (1.4826 MAD) of the host stamps about the model, 0 when
            the stream has none.
        latency_floor_ns: what was subtracted from the envelope (arrival-only streams).
        epoch: how many clock resets came before this model.
    """

    clock_id: str
    unit: TickUnit
    t_ref_tick: int
    t_ref_host_ns: int
    ns_per_tick: float
    nominal_ns_per_tick: float = 1.0
    fitted_at_host_ns: int = 0
    n_points: int = 0
    span_ns: int = 0
    source: ClockSource = "arrival_envelope"
    latency_p50_ns: float = 0.0
    latency_p99_ns: float = 0.0
    host_jitter_ns: float = 0.0
    latency_floor_ns: int = 0
    epoch: int = 0

    def __post_init__(self) -> None:
        if not (self.ns_per_tick > 0 and math.isfinite(self.ns_per_tick)):
            raise ValueError(f"ns_per_tick must be positive and finite, got {self.ns_per_tick}")
        if self.unit not in ("ns", "sample"):
            raise ValueError(f"unit must be 'ns' or 'sample', got {self.unit!r}")

    @property
    def drift_ppm(self) -> float:
        """How much faster host time runs than the device's nominal rate, in ppm."""
        return (self.ns_per_tick / self.nominal_ns_per_tick - 1.0) * 1e6

    @property
    def rate_hz(self) -> float:
        """Ticks per host second: for audio, the true sample rate measured in host time."""
        return NS_PER_S / self.ns_per_tick

    def to_host(self, tick: int | npt.ArrayLike) -> Any:
        """Host ns of ``tick`` (an int gives an int, an array an int64 array).

        The integer reference is subtracted first, so the float product only carries the
        distance from the reference (exact to well under a nanosecond for days).
        """
        if type(tick) is int or isinstance(tick, np.integer):
            return self.t_ref_host_ns + round((int(tick) - self.t_ref_tick) * self.ns_per_tick)
        d = np.asarray(tick, dtype=np.int64) - np.int64(self.t_ref_tick)
        return np.rint(d * self.ns_per_tick).astype(np.int64) + np.int64(self.t_ref_host_ns)

    def to_tick(self, t_host_ns: int) -> float:
        """The (fractional) tick at host time ``t_host_ns``: the inverse of :meth:`to_host`."""
        return self.t_ref_tick + (t_host_ns - self.t_ref_host_ns) / self.ns_per_tick

    def as_dict(self) -> dict[str, Any]:
        """A JSON-able dict (for the session's ``avrig.clocks`` metadata)."""
        d = asdict(self)
        d["drift_ppm"] = self.drift_ppm
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ClockModel:
        """The inverse of :meth:`as_dict` (derived keys such as ``drift_ppm`` are ignored).

        Raises:
            ValueError: a key is missing or a value is out of range.
        """
        kw = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        for k in ("t_ref_tick", "t_ref_host_ns", "fitted_at_host_ns", "n_points", "span_ns"):
            if k in kw:
                kw[k] = int(kw[k])
        try:
            return cls(**kw)
        except TypeError as e:
            raise ValueError(f"not a clock model: {e}") from e


def audio_sample_time(model: ClockModel, sample_index: int | npt.ArrayLike) -> Any:
    """Host ns of audio sample ``sample_index`` (int or array) through an audio clock model.

    Raises:
        ValueError: ``model`` is not a sample-count model.
    """
    if model.unit != "sample":
        raise ValueError(f"{model.clock_id} maps device ns, not audio samples")
    return model.to_host(sample_index)


def audio_sample_index(model: ClockModel, t_host_ns: int) -> float:
    """The fractional audio sample index at host time ``t_host_ns``.

    Raises:
        ValueError: ``model`` is not a sample-count model.
    """
    if model.unit != "sample":
        raise ValueError(f"{model.clock_id} maps device ns, not audio samples")
    return model.to_tick(t_host_ns)


@dataclass(frozen=True, slots=True)
class ClockFitConfig:
    """How :class:`OnlineClockFit` fits.

    Attributes:
        bucket_ns: device time per bucket; each keeps its lowest-latency reading and the sums
            of its host stamps. Memory is ``window_ns / bucket_ns`` buckets.
        window_ns: device time the fit looks back over (a few minutes: long enough to pin the
            drift, short enough to follow a crystal warming up).
        envelope_keep: fraction of bucket minima kept, lowest residual first, in each round of
            the lower-quantile regression (the slope).
        envelope_quantile: the envelope's offset is put at this quantile of the bucket minima's
            residuals (0 would be the strict lower hull, sensitive to one bad stamp).
        max_drift_ppm: a drift estimate beyond this is clamped (early fits over a second are
            noisy; no crystal is this far off).
        drift_prior_ppm: the spread of a crystal's drift assumed before any reading (a
            Gaussian prior on the host-stamp fit's slope; it matters for seconds only).
        min_buckets_for_drift: buckets the arrival envelope needs before it estimates the
            drift at all (the host-stamp fit has its prior instead).
        latency_floor_ns: the minimum transport latency, subtracted from the envelope of a
            stream without host stamps (unobservable one-way; 0 unless measured).
        reset_backwards_ns: device time stepping back by more than this is a clock reset; a
            smaller step back is a bad timestamp (the reading is refused).
        reset_ahead_ns: a reading whose device time maps more than this after its own arrival
            (impossible for a causal stream) is a clock jump, i.e. a reset.
        gap_ns: device or arrival time advancing by more than this between readings is
            reported as a gap.
        refit_ns: once warmed up, the lines are refitted at most this often (device time);
            the offset moves by drift * refit_ns in between, which is nanoseconds.
        max_events: events kept for inspection (counts are always complete).
    """

    bucket_ns: int = 250_000_000
    window_ns: int = 300 * NS_PER_S
    envelope_keep: float = 0.25
    envelope_quantile: float = 0.02
    max_drift_ppm: float = 1000.0
    drift_prior_ppm: float = 300.0
    min_buckets_for_drift: int = 8
    latency_floor_ns: int = 0
    reset_backwards_ns: int = 100_000_000
    reset_ahead_ns: int = NS_PER_S
    gap_ns: int = 500_000_000
    refit_ns: int = NS_PER_S
    max_events: int = 64

    def __post_init__(self) -> None:
        if self.bucket_ns <= 0 or self.window_ns < 4 * self.bucket_ns:
            raise ConfigError(
                f"clock fit window {self.window_ns} ns must hold at least 4 buckets of "
                f"{self.bucket_ns} ns",
                hint="Raise window_ns or lower bucket_ns.",
            )
        if not (0.0 < self.envelope_keep <= 1.0 and 0.0 <= self.envelope_quantile < 0.5):
            raise ConfigError(
                "envelope_keep must be in (0, 1] and envelope_quantile in [0, 0.5)",
                hint="Use the defaults (0.25 and 0.02) unless you measured better ones.",
            )
        if self.max_drift_ppm <= 0 or self.drift_prior_ppm <= 0 or self.min_buckets_for_drift < 2:
            raise ConfigError(
                "max_drift_ppm and drift_prior_ppm must be positive, min_buckets_for_drift >= 2",
                hint="Use the defaults (1000 ppm, 300 ppm, 8 buckets).",
            )
        if min(self.latency_floor_ns, self.reset_backwards_ns, self.reset_ahead_ns) < 0:
            raise ConfigError("latency and reset thresholds must be >= 0", hint="Fix the sign.")
        if self.gap_ns <= 0 or self.max_events < 0 or self.refit_ns < 0:
            raise ConfigError("gap_ns must be positive, max_events >= 0", hint="Fix the value.")

    @property
    def max_buckets(self) -> int:
        return self.window_ns // self.bucket_ns


@dataclass(frozen=True, slots=True)
class ClockEvent:
    """Something the fit saw: a clock reset (a new epoch begins) or a gap in the stream."""

    kind: EventKind
    clock_id: str
    tick: int
    t_arrival_ns: int
    size_ns: int
    epoch: int


class _Buckets:
    """Per-bucket lowest-latency reading and host-stamp sums, in growable numpy arrays."""

    def __init__(self, max_buckets: int) -> None:
        self.max = max_buckets
        cap = 2 * max_buckets + 2
        self.index = np.zeros(cap, np.int64)
        self.x_min = np.zeros(cap)  # device ns since the epoch's first tick (nominal)
        self.y_min = np.zeros(cap)  # arrival - first arrival - x, of the lowest reading
        self.n = np.zeros(cap, np.int64)
        self.n_h = np.zeros(cap, np.int64)
        self.sx_h = np.zeros(cap)
        self.sy_h = np.zeros(cap)
        self.start = 0
        self.stop = 0

    def __len__(self) -> int:
        return self.stop - self.start

    def add(self, b: int, x: float, y: float, yh: float | None, xh: float) -> bool:
        """Add a reading to bucket ``b``; True when it opened a new bucket."""
        opened = self.stop == self.start or b != self.index[self.stop - 1]
        if opened:
            if self.stop == len(self.index):
                keep = self.stop - self.start
                for a in (self.index, self.x_min, self.y_min, self.n, self.n_h):
                    a[:keep] = a[self.start : self.stop]
                for f in (self.sx_h, self.sy_h):
                    f[:keep] = f[self.start : self.stop]
                self.start, self.stop = 0, keep
            i = self.stop
            self.index[i], self.x_min[i], self.y_min[i] = b, x, y
            self.n[i] = self.n_h[i] = 0
            self.sx_h[i] = self.sy_h[i] = 0.0
            self.stop += 1
            while self.index[self.stop - 1] - self.index[self.start] >= self.max:
                self.start += 1
        i = self.stop - 1
        self.n[i] += 1
        if y < self.y_min[i]:
            self.x_min[i], self.y_min[i] = x, y
        if yh is not None:
            self.n_h[i] += 1
            self.sx_h[i] += xh
            self.sy_h[i] += yh
        return opened


def _lower_line(x: npt.NDArray[np.float64], y: npt.NDArray[np.float64], keep: float) -> float:
    """Slope of a lower-quantile regression: refit on the lowest ``keep`` share, 5 rounds."""
    sel = np.ones(len(x), bool)
    slope = 0.0
    for _ in range(5):
        xs, ys = x[sel], y[sel]
        xc = xs - xs.mean()
        denom = float(xc @ xc)
        if denom <= 0.0:
            break
        slope = float(xc @ (ys - ys.mean())) / denom
        r = y - slope * x
        k = max(2, math.ceil(keep * len(x)))
        cut = np.partition(r, k - 1)[k - 1]
        sel = r <= cut
    return slope


def _robust_line(
    x: npt.NDArray[np.float64],
    y: npt.NDArray[np.float64],
    w: npt.NDArray[np.float64],
    *,
    prior_slope_sd: float,
) -> tuple[float, float, float]:
    """Weighted least squares ``y = offset + slope * x``, outliers (> 4 MAD) removed, with a
    Gaussian prior of ``prior_slope_sd`` on the slope (ridge).

    The prior matters only in the first seconds, when a few noisy readings would otherwise
    give any slope (2 ms jitter over 2 s of 60 fps pins the drift to only +-300 ppm); after
    a minute it weighs nothing.

    Returns (slope, offset, jitter): jitter is the per-reading spread implied by the
    buckets' robust spread (a bucket mean of n readings spreads by sigma / sqrt(n)).
    """

    def spread(slope: float, offset: float) -> tuple[npt.NDArray[np.float64], float]:
        r = (y - offset - slope * x) * np.sqrt(w)
        return r, float(np.median(np.abs(r - np.median(r)))) * 1.4826

    def wls(sel: npt.NDArray[np.bool_], penalty: float) -> tuple[float, float]:
        ws, xs, ys = w[sel], x[sel], y[sel]
        xm, ym = float(np.average(xs, weights=ws)), float(np.average(ys, weights=ws))
        xc = xs - xm
        denom = float((ws * xc) @ xc) + penalty
        slope = float((ws * xc) @ (ys - ym)) / denom if denom > 0 else 0.0
        return slope, ym - slope * xm

    sel = np.ones(len(x), bool)
    # The jitter that weighs the prior: from an unpenalised line once there are enough
    # buckets (the drift would inflate a flat line's residuals over a long window), from a
    # flat line before (an unpenalised line through 2-5 points fits their noise).
    _, jitter = (
        spread(*wls(sel, 0.0)) if len(x) >= 6 else spread(0.0, float(np.average(y, weights=w)))
    )
    slope, offset = 0.0, 0.0
    for _ in range(3):
        slope, offset = wls(sel, (jitter / prior_slope_sd) ** 2)
        r, jitter = spread(slope, offset)
        new = np.abs(r) <= 4.0 * jitter + 1e3
        if np.array_equal(new, sel) or not new.any():
            break
        sel = new
    return slope, offset, jitter


class OnlineClockFit:
    """Fits one stream's clock model online, from (tick, arrival[, host stamp]) readings.

    ``add`` is O(1); the lines are refitted lazily when :attr:`model` is read after a bucket
    closed (a few hundred microseconds over a 5-minute window). Memory is bounded by
    ``config.window_ns / config.bucket_ns`` buckets.

    A *reset* (device time stepping back, or jumping ahead of what the host has seen) starts
    a new epoch: the old readings are forgotten and the fit starts again from the reading that
    revealed the reset. A small step back is a bad timestamp: refused, reported by ``add``.
    """

    def __init__(
        self,
        clock_id: str,
        config: ClockFitConfig | None = None,
        *,
        unit: TickUnit = "ns",
        nominal_ns_per_tick: float = 1.0,
    ) -> None:
        if not nominal_ns_per_tick > 0:
            raise ConfigError(
                f"nominal_ns_per_tick must be positive, got {nominal_ns_per_tick}",
                hint="Pass 1.0 for device ns or 1e9 / rate_hz for audio samples.",
            )
        self.clock_id = clock_id
        self.config = config or ClockFitConfig()
        self.unit: TickUnit = unit
        self.nominal = float(nominal_ns_per_tick)
        self.epoch = 0
        self.n_resets = 0
        self.n_gaps = 0
        self.events: deque[ClockEvent] = deque(maxlen=self.config.max_events)
        self._start_epoch()

    def _start_epoch(self) -> None:
        self._tick0: int | None = None
        self._h0 = 0
        self._last_tick = 0
        self._last_arrival = 0
        self._buckets = _Buckets(self.config.max_buckets)
        self._model: ClockModel | None = None
        self._stale = True
        self._fit_x = 0.0
        self._n_total = 0
        self._newest_arrival = 0

    def _event(self, kind: EventKind, tick: int, t_arrival_ns: int, size_ns: int) -> None:
        if kind == "reset":
            self.n_resets += 1
        else:
            self.n_gaps += 1
        self.events.append(ClockEvent(kind, self.clock_id, tick, t_arrival_ns, size_ns, self.epoch))

    def add(
        self,
        tick: int,
        t_arrival_ns: int,
        t_host_ns: int | None = None,
        *,
        span_ticks: int = 0,
        new_session: bool = False,
    ) -> Verdict:
        """Add one reading: the stream's ``tick`` and when it arrived.

        Args:
            tick: device ns (camera) or first sample index (audio) of the message.
            t_arrival_ns: host monotonic ns at which the message reached the driver.
            t_host_ns: the host time the device claims for ``tick``, if it gives one.
            span_ticks: ticks the message covers after ``tick`` (an audio block's length):
                a block cannot arrive before its last sample, so the arrival pairs with
                ``tick + span_ticks``.
            new_session: the device was reopened before this reading (the router saw it
                go and come back): start a new epoch whatever the ticks say, so no line is
                ever fitted across two device sessions.

        Returns:
            ``"ok"``; ``"reset"`` when this reading began a new epoch (it is used in it);
            ``"bad_timestamp"`` when it was refused (device time stepped back a little).
        """
        cfg = self.config
        verdict = self.classify(tick, t_arrival_ns, span_ticks=span_ticks)
        if new_session and self._tick0 is not None:
            verdict = "reset"
        if verdict == "bad_timestamp":
            return verdict
        if verdict == "reset":
            d_dev = (tick - self._last_tick) * self.nominal
            self.epoch += 1
            self._event("reset", tick, t_arrival_ns, int(d_dev))
            self._start_epoch()
        elif self._tick0 is not None:
            d_dev = (tick - self._last_tick) * self.nominal
            d_arr = t_arrival_ns - self._last_arrival
            if d_dev > cfg.gap_ns or d_arr > cfg.gap_ns:
                self._event("gap", tick, t_arrival_ns, int(max(d_dev, d_arr)))
        if self._tick0 is None:
            self._tick0 = tick
            self._h0 = t_arrival_ns
        x_arr = (tick + span_ticks - self._tick0) * self.nominal
        y_arr = float(t_arrival_ns - self._h0) - x_arr
        x = (tick - self._tick0) * self.nominal
        yh = None if t_host_ns is None else float(t_host_ns - self._h0) - x
        b = int(x // cfg.bucket_ns)
        opened = self._buckets.add(b, x_arr, y_arr, yh, x)
        # Refit at every bucket close while the fit is young (it changes fast), then every
        # refit_ns of device time.
        young = len(self._buckets) <= max(cfg.min_buckets_for_drift, _YOUNG_BUCKETS)
        if len(self._buckets) <= 1 or (opened and (young or x - self._fit_x >= cfg.refit_ns)):
            self._stale = True
        elif self._model is not None and yh is None:
            # The open bucket's minimum may have moved; the model is still fine between
            # bucket closes, but a reading below the envelope must pull the offset down.
            pred = self._model.to_host(tick + span_ticks)
            if t_arrival_ns < pred:
                self._stale = True
        self._last_tick = tick
        self._last_arrival = t_arrival_ns
        self._newest_arrival = max(self._newest_arrival, t_arrival_ns)
        self._n_total += 1
        return verdict

    def classify(self, tick: int, t_arrival_ns: int, *, span_ticks: int = 0) -> Verdict:
        """What :meth:`add` would make of this reading, without adding it."""
        if self._tick0 is None:
            return "ok"
        cfg = self.config
        d_dev = (tick - self._last_tick) * self.nominal
        if d_dev < -cfg.reset_backwards_ns:
            return "reset"
        if d_dev < 0:
            return "bad_timestamp"
        model = self.model
        assert model is not None
        if model.to_host(tick + span_ticks) - t_arrival_ns > cfg.reset_ahead_ns:
            return "reset"
        return "ok"

    @property
    def n_points(self) -> int:
        """Readings added in this epoch."""
        return self._n_total

    @property
    def model(self) -> ClockModel | None:
        """The current model, or None before the first reading."""
        if self._stale and self._tick0 is not None:
            self._model = self._fit()
            self._stale = False
        return self._model

    def _fit(self) -> ClockModel:
        cfg = self.config
        bk = self._buckets
        s = slice(bk.start, bk.stop)
        x, y = bk.x_min[s], bk.y_min[s]
        n_h, sx_h, sy_h = bk.n_h[s], bk.sx_h[s], bk.sy_h[s]
        lim = cfg.max_drift_ppm * 1e-6
        enough = len(x) >= cfg.min_buckets_for_drift and float(x[-1] - x[0]) > 0
        has_h = n_h > 0
        host_jitter = 0.0
        if has_h.any():
            # Host stamps are unbiased: a robust weighted least-squares line through the
            # buckets' mean stamps gives drift and offset (the least-variance line at the
            # newest reading, where the lever arm of a wrong slope would hurt most).
            w = n_h[has_h].astype(np.float64)
            mx, my = sx_h[has_h] / w, sy_h[has_h] / w
            drift, offset, host_jitter = _robust_line(
                mx, my, w, prior_slope_sd=cfg.drift_prior_ppm * 1e-6
            )
            drift = min(max(drift, -lim), lim)
            source: ClockSource = "host_stamps"
        else:
            drift = _lower_line(x, y, cfg.envelope_keep) if enough else 0.0
            drift = min(max(drift, -lim), lim)
            r = y - drift * x
            offset = float(np.quantile(r, cfg.envelope_quantile)) - cfg.latency_floor_ns
            source = "arrival_envelope"
        lat_q = np.quantile(y - drift * x - offset, [0.5, 0.99])
        # Reference at the newest reading, integer, so extrapolation is short and exact.
        assert self._tick0 is not None
        t_ref_tick = self._last_tick
        x_ref = (t_ref_tick - self._tick0) * self.nominal
        self._fit_x = x_ref
        t_ref_host = self._h0 + round(offset + (1.0 + drift) * x_ref)
        return ClockModel(
            clock_id=self.clock_id,
            unit=self.unit,
            t_ref_tick=int(t_ref_tick),
            t_ref_host_ns=int(t_ref_host),
            ns_per_tick=self.nominal * (1.0 + drift),
            nominal_ns_per_tick=self.nominal,
            fitted_at_host_ns=int(self._newest_arrival),
            n_points=int(bk.n[s].sum()),
            span_ns=int(x[-1] - x[0]) if len(x) else 0,
            source=source,
            latency_p50_ns=float(lat_q[0]),
            latency_p99_ns=float(lat_q[1]),
            host_jitter_ns=host_jitter,
            latency_floor_ns=cfg.latency_floor_ns,
            epoch=self.epoch,
        )


SegmentStart = Literal["start", "device reset", "unplugged", "reopened", "clock reset"]
SEGMENT_STARTS: tuple[str, ...] = ("start", "device reset", "unplugged", "reopened", "clock reset")


@dataclass(frozen=True, slots=True)
class ClockSegment:
    """One device session of one stream: its own clock model and the span it covers.

    A take has one segment per stream unless a device went away and came back (an OAK
    reset, a microphone unplugged) or its clock restarted: each session's offset and drift
    are fitted on that session's readings alone, never across the break.

    Attributes:
        stream: ``rgb``, ``depth`` or ``audio``.
        index: 0, 1, ... in the take.
        model: the session's final clock model (what its ticks map through).
        t_first_host_ns, t_last_host_ns: host times (MCAP log_time) of the session's first
            and last recorded message: a message of the stream belongs to the segment whose
            span holds its log time.
        tick_first, tick_last: the same messages' ticks (device ns, or first sample).
        n_messages: messages of the stream recorded in the session.
        began: why the session began: ``start`` (the take's start), ``device reset`` (the
            device rebooted: clock and sequence numbers restarted), ``unplugged`` (it was
            gone and came back), ``reopened`` (the driver reopened it after a stream
            error), ``clock reset`` (its clock jumped with no outage seen).
    """

    stream: str
    index: int
    model: ClockModel
    t_first_host_ns: int
    t_last_host_ns: int
    tick_first: int
    tick_last: int
    n_messages: int
    began: str = "start"

    def as_dict(self) -> dict[str, Any]:
        return {
            "stream": self.stream,
            "index": self.index,
            "model": self.model.as_dict(),
            "t_first_host_ns": self.t_first_host_ns,
            "t_last_host_ns": self.t_last_host_ns,
            "tick_first": self.tick_first,
            "tick_last": self.tick_last,
            "n_messages": self.n_messages,
            "began": self.began,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ClockSegment:
        """The inverse of :meth:`as_dict`.

        Raises:
            ValueError: a key is missing or a value is out of range.
        """
        try:
            return cls(
                stream=str(d["stream"]),
                index=int(d["index"]),
                model=ClockModel.from_dict(d["model"]),
                t_first_host_ns=int(d["t_first_host_ns"]),
                t_last_host_ns=int(d["t_last_host_ns"]),
                tick_first=int(d["tick_first"]),
                tick_last=int(d["tick_last"]),
                n_messages=int(d["n_messages"]),
                began=str(d.get("began", "start")),
            )
        except (KeyError, TypeError) as e:
            raise ValueError(f"not a clock segment: {e!r}") from e


@dataclass(frozen=True, slots=True)
class StreamGap:
    """The span between two sessions of a stream, in which nothing of it was recorded.

    ``t_from_ns`` is the host time of the last message before, ``t_to_ns`` of the first
    after (so a 60 fps stream's gap is at least a frame period even with no outage);
    ``reason`` is the next session's ``began``.
    """

    stream: str
    reason: str
    t_from_ns: int
    t_to_ns: int

    @property
    def duration_ns(self) -> int:
        return self.t_to_ns - self.t_from_ns

    def as_dict(self) -> dict[str, Any]:
        return {
            "stream": self.stream,
            "reason": self.reason,
            "t_from_ns": self.t_from_ns,
            "t_to_ns": self.t_to_ns,
            "duration_ns": self.duration_ns,
        }


def gaps_between(segments: list[ClockSegment]) -> list[StreamGap]:
    """The gaps between consecutive segments of one stream (in take order)."""
    ordered = sorted(segments, key=lambda s: s.index)
    return [
        StreamGap(b.stream, b.began, a.t_last_host_ns, b.t_first_host_ns)
        for a, b in itertools.pairwise(ordered)
    ]


def segment_at(segments: list[ClockSegment], t_host_ns: int) -> ClockSegment:
    """The segment a message recorded at host time ``t_host_ns`` belongs to: the one whose
    span holds it, else the nearest (a message pinned at a reset lies just outside).

    Raises:
        ValueError: ``segments`` is empty.
    """
    if not segments:
        raise ValueError("no clock segments")
    best, best_d = segments[0], math.inf
    for s in segments:
        if s.t_first_host_ns <= t_host_ns <= s.t_last_host_ns:
            return s
        d = min(abs(t_host_ns - s.t_first_host_ns), abs(t_host_ns - s.t_last_host_ns))
        if d < best_d:
            best, best_d = s, d
    return best
