"""A performance: a take's timeline of speech, face controls and head pose, from a seed.

``build_performance`` draws sentences from the corpus, synthesises them with Festival or
espeak-ng (cached), changes the take's voice (pitch, formants, tempo), lays them out with
seeded pauses (some lengthened to hold a silent mouth action), finds each /p b/ burst in the
audio, and combines the speech controls (:mod:`sim.visemes`, with a per-phone lead, per-
utterance gains and the releases pinned to the bursts: a :class:`~sim.visemes.Delivery`),
the expressions over utterances and the mouth actions in pauses
(:class:`~sim.behaviour.ExpressionLayer`) and the non-speech behaviour
(:mod:`sim.behaviour`). The microphone hears the track through a room and a microphone
response (:mod:`sim.audio_mix`). The result is
a set of arrays (audio, phones) plus vectorised functions of time (blendshapes, head pose)
that the renderer and the sim microphone sample at their own clocks' times.

Time is performance time in seconds: 0 = audio sample 0 of the clean track.

Long takes loop: at most ``max_syntheses`` distinct sentences are synthesised (about 40
for a 10-minute take); once all have been spoken, they are spoken again in a fresh seeded
order with new pauses. Looping keeps synthesis bounded and the cache small; the looping is
invisible to a model of lips from sound, since each repetition gets its own pauses and its
own blinks, gaze and head motion.

An enrollment take (``kind="enrollment"``) performs the script it is given
(``PerformanceConfig.enrollment``: held expressions and a spoken "pa-ba-pa", from the
production protocol via the CLI wiring) as a person does (:func:`sim.behaviour.perform_enrollment`),
with the head turning; its clean audio is silence but for the spoken prompt. A shorter
``duration_s`` cuts the script, a longer one ends in neutral.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from capture.errors import ConfigError
from sim import audio_mix, behaviour, corpus, speech, visemes
from sim.behaviour import EnrollmentBehaviour
from sim.config import ScriptStep
from sim.speech import RATE_HZ, SILENCE_LABEL, Phone

if TYPE_CHECKING:
    from sim.config import SimConfig

_MEAN_SLOT_S = 3.0  # a corpus sentence plus its pause, for sizing the synthesis batch


@dataclass(frozen=True)
class PerformanceConfig:
    """What to perform. ``voice`` is a key of :data:`sim.speech.VOICES` or an espeak-ng
    voice; the babble (when on) is another Festival voice at ``babble_db`` below the talker.
    The fields after ``behaviour`` default to the plain model (no lead jitter, no variation,
    no expressions or mouth actions, the voice as synthesised, a dry room, a flat mic); a
    sim config's defaults turn them on (:meth:`from_sim`)."""

    seed: int
    duration_s: float
    voice: str = "kal"
    lead_ms: float = 80.0
    snr_db: float = 30.0
    babble: bool = False
    babble_db: float = -15.0
    pause_range_s: tuple[float, float] = (0.3, 1.2)
    kind: str = "speech"
    max_syntheses: int = 40
    style: visemes.SpeechStyle = field(default_factory=visemes.SpeechStyle)
    behaviour: behaviour.BehaviourConfig = field(default_factory=behaviour.BehaviourConfig)
    lead_jitter: float = 0.0
    utterance_gain_sd: float = 0.0
    emotion_p: float = 0.0
    emotion_intensity: tuple[float, float] = (0.3, 1.0)
    mouth_actions_per_min: float = 0.0
    voice_shift: speech.VoiceShift = field(default_factory=speech.VoiceShift)
    rt60_s: float = 0.0
    drr_db: float = 6.0
    mic_colour: bool = False
    enrollment: tuple[ScriptStep, ...] = ()
    enroll: EnrollmentBehaviour = field(default_factory=EnrollmentBehaviour)

    @classmethod
    def from_sim(cls, sim: SimConfig) -> PerformanceConfig:
        """The performance a sim config describes: its speech and behaviour sections, with
        the speaker's articulation (gain, jaw range, asymmetry) drawn from ``subject.seed``."""
        sp, bh = sim.speech, sim.behaviour
        rng = np.random.default_rng([sim.subject.seed, 0xA27])
        style = visemes.SpeechStyle(
            gain=float(rng.uniform(sp.articulation_min, sp.articulation_max)),
            jaw_gain=float(rng.uniform(sp.jaw_gain_min, sp.jaw_gain_max)),
            asymmetry=float(rng.uniform(-sp.asymmetry_max, sp.asymmetry_max)),
        )
        take = np.random.default_rng([sim.seed, 0x7A4E])
        pitch, formant, tempo = take.standard_normal(3)
        shift = speech.VoiceShift(
            pitch_st=float(np.clip(sp.pitch_sd_st * pitch, -12, 12)),
            formant_ratio=float(np.clip(np.exp(sp.formant_sd * formant), 0.7, 1.4)),
            tempo=float(np.clip(np.exp(sp.tempo_sd * tempo), 0.6, 1.6)),
        )
        rt60 = float(take.uniform(0.0, sp.rt60_max_s))
        drr = float(take.uniform(sp.drr_min_db, sp.drr_max_db))
        voice = sp.voice
        if voice == "any":  # Festival or espeak-ng with equal odds, then any voice of it
            pick = np.random.default_rng([sim.seed, 0x701CE])
            pool = sorted(speech.VOICES) if pick.random() < 0.5 else speech.espeak_voices()
            voice = str(pool[int(pick.integers(len(pool)))])
        return cls(
            seed=sim.seed, duration_s=sim.duration_s, voice=voice, lead_ms=sp.lead_ms,
            snr_db=sp.snr_db, babble=sp.babble, kind=sim.kind, style=style,
            lead_jitter=sp.lead_jitter, utterance_gain_sd=sp.utterance_gain_sd,
            emotion_p=bh.emotion_p, emotion_intensity=(bh.emotion_min, bh.emotion_max),
            mouth_actions_per_min=bh.mouth_actions_per_min, enrollment=sim.enrollment,
            voice_shift=shift, rt60_s=rt60, drr_db=drr, mic_colour=sp.mic_colour,
            enroll=EnrollmentBehaviour(
                reaction_s=(bh.enroll_reaction_min_s, bh.enroll_reaction_max_s),
                gain_sd=bh.enroll_gain_sd, coactivation=bh.enroll_coactivation,
                drift=bh.enroll_drift, tremor=bh.enroll_tremor,
            ),
        )  # fmt: skip

    def __post_init__(self) -> None:
        if not 0.5 <= self.duration_s <= 4 * 3600:
            raise ConfigError(f"duration_s={self.duration_s}.", hint="Use 0.5 s to 4 h.")
        if not speech.is_voice(self.voice):
            raise ConfigError(
                f"voice={self.voice!r}.",
                hint=f"Use one of {sorted(speech.VOICES)} or an espeak-ng voice 'espeak:en-us+f3'.",
            )
        if not 0.0 <= self.lead_ms <= 300.0:
            raise ConfigError(f"lead_ms={self.lead_ms}.", hint="Use 0-300 ms (default 80).")
        lo, hi = self.pause_range_s
        if not 0.0 <= lo <= hi <= 10.0:
            raise ConfigError(f"pause_range_s={self.pause_range_s}.", hint="Use e.g. (0.3, 1.2).")
        if self.kind not in ("speech", "enrollment"):
            raise ConfigError(f"kind={self.kind!r}.", hint="Use 'speech' or 'enrollment'.")
        if not 1 <= self.max_syntheses <= len(corpus.sentences()):
            raise ConfigError(
                f"max_syntheses={self.max_syntheses}.",
                hint=f"Use 1..{len(corpus.sentences())} (the corpus size).",
            )
        # Checked here so a bad level fails when the config is built, not mid-synthesis.
        _mix(self, self.babble_db if self.babble else None)


@dataclass(frozen=True)
class PlacedUtterance:
    """A sentence as spoken in the take: its text and span in performance seconds."""

    text: str
    voice: str
    start_s: float
    end_s: float


@dataclass(frozen=True, eq=False)
class Performance:
    """A take's timeline. Arrays are read-only; methods are pure functions of time."""

    config: PerformanceConfig
    audio: np.ndarray
    mic_audio: np.ndarray
    rate_hz: int
    phones: tuple[Phone, ...]
    utterances: tuple[PlacedUtterance, ...]
    subject: behaviour.Behaviour
    enrollment: tuple[behaviour.PerformedHold, ...] = ()
    delivery: visemes.Delivery | None = None
    layer: behaviour.ExpressionLayer | None = None

    @property
    def duration_s(self) -> float:
        return len(self.audio) / self.rate_hz

    def blendshapes(self, t_s: np.ndarray) -> np.ndarray:
        """``(N, 52)`` float32 in [0, 1]: speech controls plus behaviour at times ``t_s``."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if self.config.kind == "enrollment":
            held = behaviour.enrollment_blendshapes(self.enrollment, t).astype(np.float64)
            blink = self.subject.blink(t)
            for i in (0, 7):  # eyeBlinkLeft/Right: natural blinks over the held poses
                held[:, i] = np.maximum(held[:, i], blink)
            if self.utterances:  # the spoken calibration prompt
                held += visemes.speech_controls(
                    self.phones, t, self.config.lead_ms, self.config.style, self.delivery
                )
            return np.clip(held, 0.0, 1.0).astype(np.float32)
        w = visemes.speech_controls(
            self.phones, t, self.config.lead_ms, self.config.style, self.delivery
        ).astype(np.float64)
        if self.layer is not None:
            w += self.layer.blendshapes(t)
        w = w + self.subject.blendshapes(t)
        return np.clip(w, 0.0, 1.0).astype(np.float32)

    def head_pose(self, t_s: np.ndarray) -> np.ndarray:
        """``(N, 6)`` float64: ``rx ry rz`` (rad, axis-angle) ``tx ty tz`` (mm), camera frame."""
        if self.config.kind == "enrollment":
            return behaviour.enrollment_head_pose(self.config.seed, t_s)
        return self.subject.head_pose(t_s)

    def bilabial_release_s(self) -> np.ndarray:
        """True instants the lips part at each /p b/ with a burst (performance seconds, sorted):
        the lip gap crosses ``visemes.LIPS_CLOSED_GAP`` at the audio's burst onset."""
        if self.delivery is None:
            return np.zeros(0)
        r = self.delivery.release_s
        return np.sort(r[~np.isnan(r)])

    def phone_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``start_s``, ``end_s`` (float64) and ``label`` (str) arrays, for the truth file."""
        return (
            np.array([p.start_s for p in self.phones]),
            np.array([p.end_s for p in self.phones]),
            np.array([p.label for p in self.phones]),
        )


def build_performance(cfg: PerformanceConfig, cache_dir: Path | str | None = None) -> Performance:
    """Build the take described by ``cfg`` (synthesising, or reading the speech cache).

    Args:
        cfg: the performance.
        cache_dir: the speech cache (default :func:`sim.speech.default_cache_dir`).

    Raises:
        MissingBackend: festival or a voice is not installed (speech takes only).
        ConfigError: an invalid config.
    """
    n_total = round(cfg.duration_s * RATE_HZ)
    mix = _mix(cfg, cfg.babble_db if cfg.babble else None)
    if cfg.kind == "enrollment":
        return _frozen(_enrollment(cfg, cache_dir))

    rng = np.random.default_rng([cfg.seed, 0x5EEC])
    k = min(cfg.max_syntheses, int(np.ceil(cfg.duration_s / _MEAN_SLOT_S)) + 1)
    texts = corpus.draw(int(rng.integers(2**31)), k)
    utts = speech.synthesize_many(list(texts), cfg.voice, cache_dir)
    utts = [speech.shift_voice(u, cfg.voice_shift, cache_dir) for u in utts]
    clean = np.zeros(n_total, np.int16)
    phones: list[Phone] = []
    placed: list[PlacedUtterance] = []
    emphasis: list[float] = []
    bursts: dict[int, float] = {}
    action_pauses: list[tuple[float, float]] = []
    t = float(rng.uniform(*cfg.pause_range_s))
    order: list[int] = []
    while t < cfg.duration_s:
        if not order:
            order = list(rng.permutation(len(utts)))
        u = utts[order.pop(0)]
        start_s = _place(u, t, clean, phones, bursts, cfg.duration_s)
        placed.append(PlacedUtterance(u.text, u.voice, start_s,
                                      min(start_s + u.duration_s, cfg.duration_s)))  # fmt: skip
        emphasis.append(start_s + _stressed_vowel_s(u.phones))
        pause = float(rng.uniform(*cfg.pause_range_s))
        if rng.random() < _action_pause_p(cfg):  # a pause long enough for a silent action
            pause += float(rng.uniform(1.0, 1.7))
            action_pauses.append((start_s + u.duration_s, start_s + u.duration_s + pause))
        t = start_s + u.duration_s + pause
    subject = behaviour.Behaviour(cfg.seed, cfg.duration_s, cfg.behaviour, np.array(emphasis))
    babble = _babble(cfg, rng, cache_dir) if cfg.babble else None
    mic = audio_mix.mix_microphone(clean, mix, cfg.seed, babble)
    tiled = _tile_with_silence(phones, cfg.duration_s)
    delivery = _delivery(cfg, tiled, placed, bursts)
    spans = [(u.start_s, u.end_s) for u in placed]
    layer = behaviour.ExpressionLayer(
        cfg.seed, spans, action_pauses, cfg.emotion_p, cfg.emotion_intensity, 1.0
    )
    return _frozen(
        Performance(cfg, clean, mic, RATE_HZ, tiled, tuple(placed), subject, (), delivery, layer)
    )


def _place(
    u: speech.Utterance, t_s: float, clean: np.ndarray, phones: list[Phone],
    bursts: dict[int, float], duration_s: float,
) -> float:  # fmt: skip
    """Write an utterance into the clean track at ``t_s`` (whole samples), its /p b/ closures
    sealed up to their bursts (:func:`sim.speech.seal_bilabials`), append its phones and
    those bursts (take seconds); returns where it starts."""
    a = round(t_s * RATE_HZ)
    b = min(a + len(u.samples), len(clean))
    found = speech.bilabial_bursts_s(u.samples, u.phones)
    clean[a:b] = speech.seal_bilabials(u.samples, u.phones, found)[: b - a]
    start_s = a / RATE_HZ
    for p, burst in zip(u.phones, found, strict=True):
        s, e = start_s + p.start_s, min(start_s + p.end_s, duration_s)
        if s < duration_s:
            phones.append(Phone(s, e, p.label))
            if not np.isnan(burst) and start_s + burst < duration_s:
                bursts[_phone_key(s)] = start_s + float(burst)
    return start_s


def _enrollment(cfg: PerformanceConfig, cache_dir: Path | str | None) -> Performance:
    """The given script performed: holds as a person holds them, spoken prompts (the
    "pa-ba-pa" calibration) synthesised and said after a reaction delay."""
    n_total = round(cfg.duration_s * RATE_HZ)
    holds = behaviour.perform_enrollment(cfg.enrollment, cfg.seed, cfg.enroll)
    subject = behaviour.Behaviour(cfg.seed, cfg.duration_s, cfg.behaviour)
    clean = np.zeros(n_total, np.int16)
    phones: list[Phone] = []
    placed: list[PlacedUtterance] = []
    bursts: dict[int, float] = {}
    rng = np.random.default_rng([cfg.seed, 0x5A1D])
    for st in (s for s in cfg.enrollment if s.say):
        u = speech.shift_voice(
            speech.synthesize(st.say, cfg.voice, cache_dir), cfg.voice_shift, cache_dir
        )
        t = st.start_s + float(rng.uniform(*cfg.enroll.reaction_s))
        if t + u.duration_s > cfg.duration_s:
            continue
        start_s = _place(u, t, clean, phones, bursts, cfg.duration_s)
        placed.append(PlacedUtterance(u.text, u.voice, start_s, start_s + u.duration_s))
    mic = audio_mix.mix_microphone(clean, _mix(cfg, None), cfg.seed)
    tiled = _tile_with_silence(phones, cfg.duration_s)
    delivery = _delivery(cfg, tiled, placed, bursts)
    return Performance(cfg, clean, mic, RATE_HZ, tiled, tuple(placed), subject, holds, delivery)


def _mix(cfg: PerformanceConfig, babble_db: float | None) -> audio_mix.MixConfig:
    return audio_mix.MixConfig(snr_db=cfg.snr_db, babble_db=babble_db, rt60_s=cfg.rt60_s,
                               drr_db=cfg.drr_db, mic_colour=cfg.mic_colour)  # fmt: skip


def _action_pause_p(cfg: PerformanceConfig) -> float:
    """Chance that a pause is lengthened to hold a silent mouth action, so that about
    ``mouth_actions_per_min`` of them happen per minute of take."""
    return min(1.0, cfg.mouth_actions_per_min * _MEAN_SLOT_S / 60.0)


def _phone_key(start_s: float) -> int:
    return round(start_s * 1e7)


def _delivery(
    cfg: PerformanceConfig,
    phones: tuple[Phone, ...],
    placed: list[PlacedUtterance],
    bursts: dict[int, float],
) -> visemes.Delivery:
    """Per-phone leads (context-dependent, mean ``lead_ms``), per-utterance gains (log-normal,
    ``utterance_gain_sd``) and the /p b/ releases pinned to their bursts."""
    n = len(phones)
    lead = visemes.phone_leads_s(phones, cfg.lead_ms, cfg.seed, cfg.lead_jitter)
    rng = np.random.default_rng([cfg.seed, 0x6A1])
    u_gain = np.exp(cfg.utterance_gain_sd * rng.standard_normal((len(placed) + 1, 2)))
    u_starts = np.array([u.start_s for u in placed])
    starts = np.array([p.start_s for p in phones])
    which = np.searchsorted(u_starts, starts + 1e-9, side="right") - 1  # -1: before the first
    gain, jaw_gain = u_gain[which + 1, 0], u_gain[which + 1, 1]
    # A release is pinned where the lips open into a following sound: not into another
    # bilabial ("top bun": they stay closed) nor into a pause (an utterance-final /p/).
    release = np.array([
        bursts.get(_phone_key(p.start_s), np.nan)
        if k + 1 < n and visemes.viseme_of(phones[k + 1].label) not in ("PBM", "SIL")
        else np.nan
        for k, p in enumerate(phones)
    ])  # fmt: skip
    return visemes.Delivery(lead, gain, jaw_gain, release) if n else visemes.Delivery.constant(0, 0)


def _stressed_vowel_s(phones: tuple[Phone, ...]) -> float:
    """Centre of the utterance's longest vowel: a cheap stand-in for its nuclear stress."""
    vowels = [p for p in phones if p.label[0] in "aeiou"]
    if not vowels:
        return 0.5 * (phones[0].start_s + phones[-1].end_s)
    p = max(vowels, key=lambda q: q.end_s - q.start_s)
    return 0.5 * (p.start_s + p.end_s)


def _babble(
    cfg: PerformanceConfig, rng: np.random.Generator, cache_dir: Path | str | None
) -> np.ndarray:
    """A few sentences in the other voice, back to back (looped by the mixer)."""
    other = next(v for v in speech.VOICES if v != cfg.voice)
    texts = corpus.draw(int(rng.integers(2**31)), min(6, len(corpus.sentences())))
    utts = speech.synthesize_many(list(texts), other, cache_dir)
    return np.concatenate([u.samples for u in utts])


def _tile_with_silence(phones: list[Phone], duration_s: float) -> tuple[Phone, ...]:
    """Fill the gaps between utterances with ``pau`` and merge adjacent pauses, so the
    phones tile ``[0, duration_s]`` and a long pause is one silence the face relaxes in."""
    out: list[Phone] = []
    t = 0.0
    for p in [*phones, Phone(duration_s, duration_s, SILENCE_LABEL)]:
        if p.start_s > t:
            out.append(Phone(t, p.start_s, SILENCE_LABEL))
        if p.end_s > p.start_s:
            out.append(p)
        t = max(t, p.end_s)
    merged: list[Phone] = []
    for p in out:
        if merged and p.label == SILENCE_LABEL and merged[-1].label == SILENCE_LABEL:
            merged[-1] = Phone(merged[-1].start_s, p.end_s, SILENCE_LABEL)
        else:
            merged.append(p)
    return tuple(merged)


def _frozen(perf: Performance) -> Performance:
    for a in (perf.audio, perf.mic_audio):
        a.flags.writeable = False
    return perf


__all__ = [
    "Performance",
    "PerformanceConfig",
    "PlacedUtterance",
    "build_performance",
]
