"""The A/V offset check of a take: how late the sound is against the lips.

The lips' opening (``jawOpen - mouthClose`` of the labels, at each RGB frame's host time)
and the speech envelope (RMS of 10 ms hops of the audio, each hop placed on the host
timeline through the take's fitted audio clock model, never by block arrival; taken in log
units, floored 60 dB under its peak, so that every syllable counts and not only the
loudest vowels) are both resampled to 100 Hz on host time, high-passed (1 s moving mean
removed) and normalised; the lag maximising their cross-correlation is refined by a
parabola through the peak and its neighbours (sub-frame, sub-hop resolution). The lips'
frame rate does not move it: the same lips at 30 and 60 fps read within 0.5 ms.

Lips lead their sound: a mouth opens about 50-100 ms before the vowel it makes is heard,
so even a perfectly synchronised take shows the envelope *after* the mouth. The check
subtracts a calibrated constant ``expected_lead_ms`` (default :data:`SIM_LIP_LEAD_MS` = 92
ms: the median raw lag of the sim's *true* lips against the envelope over 25 sim takes,
30 and 60 fps, 4-12 s, voices kal and slt, latency taken off; the sim's
``speech.lead_ms`` is 80, the envelope's own rise adds the rest, and the content moves it
from take to take, std 3.7 ms, 83-98 ms; for real speech the literature puts the lead at
50-100 ms, so calibrate it on a take with a known-good sync and pass it with
``--av-lead-ms``). What is reported is ``audio_late_ms``: positive when the sound comes
later than it should (e.g. microphone latency), negative when early. The production
budget (EBU R37 / ITU-R BT.1359): audio at most 5 ms early and 15 ms late.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

SIM_LIP_LEAD_MS = 92.0  # the simulator's lips-to-envelope lag at zero latency (see above)
BUDGET_EARLY_MS = 5.0
BUDGET_LATE_MS = 15.0
GRID_HZ = 100.0
ENVELOPE_FLOOR = 1e-3  # of the envelope's peak (-60 dB): the log envelope's floor


@dataclass(frozen=True)
class AvOffset:
    """Result of the check (times in ms)."""

    audio_late_ms: float  # measured lag minus the expected lead; + = sound late
    raw_lag_ms: float  # lag of the envelope behind the lips, as measured
    expected_lead_ms: float
    correlation: float  # peak normalised cross-correlation (below ~0.2: not trustworthy)
    within_budget: bool
    reliable: bool
    note: str = ""

    def as_dict(self) -> dict[str, float | bool | str]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    def warning(self) -> str | None:
        """A line for the operator when the take is outside the budget or unmeasurable."""
        if not self.reliable:
            return f"A/V offset not measurable ({self.note})"
        if self.within_budget:
            return None
        side = "late" if self.audio_late_ms > 0 else "early"
        return (
            f"audio {abs(self.audio_late_ms):.1f} ms {side}: outside the production budget "
            f"(-{BUDGET_EARLY_MS:.0f}/+{BUDGET_LATE_MS:.0f} ms, EBU R37)"
        )


def speech_envelope(
    samples: npt.NDArray[np.int16], first_sample_t_ns: F64, rate_hz: float
) -> tuple[F64, F64]:
    """RMS of 10 ms hops: (host ns of each hop's centre, RMS). ``first_sample_t_ns`` is the
    host time of every sample (from the clock model), so gaps and drift are honoured."""
    hop = max(1, round(rate_hz / 100.0))
    n = len(samples) // hop
    x = samples[: n * hop].astype(np.float64).reshape(n, hop)
    rms = np.sqrt((x * x).mean(axis=1))
    t = first_sample_t_ns[: n * hop].reshape(n, hop).mean(axis=1)
    return t, rms


def _log_envelope(envelope: F64) -> F64:
    """The envelope in log units (natural log of RMS), floored 60 dB under its peak.

    Why: on the linear RMS the loudest vowels dominate the correlation, and with them the
    content: the lag read from the sim's own true lips spread over 80-107 ms across 25
    takes (std 6.6 ms); on the log envelope every syllable counts alike (83-98 ms, std
    3.7 ms). The floor keeps digital silence finite."""
    env = np.asarray(envelope, dtype=np.float64)
    peak = float(env.max()) if env.size else 0.0
    return np.log(env + max(peak, 1e-12) * ENVELOPE_FLOOR)


def _prep(t_ns: F64, y: F64, grid_ns: F64) -> F64:
    g = np.interp(grid_ns, t_ns, y)
    k = int(GRID_HZ)  # 1 s moving mean removed: only the syllable rhythm is left
    trend = np.convolve(g, np.ones(k) / k, mode="same")
    g = g - trend
    sd = g.std()
    return g / sd if sd > 0 else g


def estimate_av_offset(
    mouth_t_ns: F64,
    mouth_open: F64,
    env_t_ns: F64,
    envelope: F64,
    *,
    expected_lead_ms: float = SIM_LIP_LEAD_MS,
    max_lag_ms: float = 400.0,
) -> AvOffset:
    """Cross-correlate the lip opening with the speech envelope (see the module docstring).

    Args:
        mouth_t_ns, mouth_open: the labels' host times and ``jawOpen - mouthClose``.
        env_t_ns, envelope: :func:`speech_envelope` of the take's audio.
    """
    if len(mouth_t_ns) < 50 or len(env_t_ns) < 50:
        return AvOffset(np.nan, np.nan, expected_lead_ms, 0.0, False, False, "take too short")
    t0 = max(mouth_t_ns[0], env_t_ns[0])
    t1 = min(mouth_t_ns[-1], env_t_ns[-1])
    if t1 - t0 < 3e9:
        return AvOffset(np.nan, np.nan, expected_lead_ms, 0.0, False, False,
                        "less than 3 s of overlap")  # fmt: skip
    step_ns = 1e9 / GRID_HZ
    grid = np.arange(t0, t1, step_ns)
    a = _prep(mouth_t_ns, mouth_open, grid)
    b = _prep(env_t_ns, _log_envelope(envelope), grid)
    max_lag = int(max_lag_ms / 1000.0 * GRID_HZ)
    lags = np.arange(-max_lag, max_lag + 1)
    n = len(grid)
    cc = np.empty(len(lags))
    for i, lag in enumerate(lags):  # envelope shifted: b[t + lag] against a[t]
        if lag >= 0:
            x, y = a[: n - lag], b[lag:]
        else:
            x, y = a[-lag:], b[: n + lag]
        cc[i] = float(np.dot(x, y) / max(len(x), 1))
    k = int(np.argmax(cc))
    frac = 0.0
    if 0 < k < len(cc) - 1:
        den = cc[k - 1] - 2 * cc[k] + cc[k + 1]
        if den < 0:
            frac = float(np.clip(0.5 * (cc[k - 1] - cc[k + 1]) / den, -0.5, 0.5))
    raw_ms = (lags[k] + frac) * 1000.0 / GRID_HZ
    late = raw_ms - expected_lead_ms
    reliable = bool(cc[k] > 0.15) and 0 < k < len(cc) - 1
    note = "" if reliable else f"weak correlation {cc[k]:.2f} (no speech, or lips not seen)"
    within = -BUDGET_EARLY_MS <= late <= BUDGET_LATE_MS
    return AvOffset(float(late), float(raw_ms), expected_lead_ms, float(cc[k]), bool(within),
                    reliable, note)  # fmt: skip
