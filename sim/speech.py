"""Real speech for the simulator: Festival's audio and its phone timing.

Festival runs in batch mode on a Scheme script we write: for each sentence it synthesises an
utterance, saves the waveform (``utt.save.wave ... 'riff``) and the segment relation
(``utt.save.segs``: one line per phone with its END time in seconds). One festival process
serves a whole batch of sentences, because its start-up costs as much as a sentence.

Voices (Debian packages; every American English Festival voice Debian ships that can be
installed together): ``kal`` = ``voice_kal_diphone`` (festvox-kallpc16k, 16 kHz), ``ked`` =
``voice_ked_diphone`` (festvox-kdlpc16k, 16 kHz) and ``slt`` = ``voice_cmu_us_slt_arctic_hts``
(festvox-us-slt-hts, which writes 32 kHz here). The 8 kHz packages of kal and ked conflict
with the 16 kHz ones (the same speakers at a narrower band; the mic colouring of
:mod:`sim.audio_mix` covers narrow bands).
Everything returned is 16 kHz mono int16: other rates are resampled (polyphase, scipy).

Phone labels are Festival's US phone set (radio phones): ``pau`` for silence, then e.g.
``p b m f v th dh t d n s z sh zh ch jh k g ng hh l r w y`` and the vowels
``aa ae ah ao aw ax axr ay eh el em en er ey ih iy ow oy uh uw``.

espeak-ng (Debian's ``espeak-ng``) adds every English voice it has with each of its voice
variants, named ``espeak:<language>+<variant>`` (e.g. ``espeak:en-us+f3``;
:func:`espeak_voices` lists them). Its phone timing comes from the synthesiser itself:
libespeak-ng, driven in-process through ctypes with phoneme events on, reports each phoneme's
first sample as it synthesises it (``espeak_EVENT.sample``), so phone boundaries are where
espeak-ng put its phonemes, not an alignment after the fact. Its phoneme names are mapped to
Festival's US phone set (:data:`ESPEAK_TO_RADIO`); espeak writes 22.05 kHz, resampled to
16 kHz like Festival's 32 kHz voices.

Results are cached on disk, keyed by (text, voice, synthesiser version), so CI and the demo
synthesise each sentence once. A cache file is written to a temporary name and renamed, so
concurrent runs never read a half-written entry.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import wave
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from math import gcd
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from capture.errors import AvrigError, ConfigError, MissingBackend

RATE_HZ = 16_000
VOICES: dict[str, str] = {
    "kal": "voice_kal_diphone",
    "ked": "voice_ked_diphone",
    "slt": "voice_cmu_us_slt_arctic_hts",
}
_VOICE_PACKAGES = {
    "kal": "festvox-kallpc16k",
    "ked": "festvox-kdlpc16k",
    "slt": "festvox-us-slt-hts",
}
_INSTALL_HINT = (
    "sudo apt-get install festival festvox-kallpc16k festvox-kdlpc16k festvox-us-slt-hts"
)
_CACHE_FORMAT = 1  # bump when the cached content changes meaning
SILENCE_LABEL = "pau"


class Phone(NamedTuple):
    """One phone: its span in seconds (from the utterance's, or the take's, sample 0)."""

    start_s: float
    end_s: float
    label: str


@dataclass(frozen=True, eq=False)
class Utterance:
    """A synthesised sentence: 16 kHz mono int16 samples and phones tiling them.

    The phones cover ``[0, duration_s]`` without gaps: the first starts at 0 and the last
    ends at the last sample (Festival's last segment can end a few ms before its waveform;
    the final ``pau`` is stretched to it).
    """

    text: str
    voice: str
    samples: np.ndarray
    phones: tuple[Phone, ...]
    rate_hz: int = RATE_HZ
    source_rate_hz: int = RATE_HZ
    festival_version: str = ""
    from_cache: bool = field(default=False, compare=False)

    @property
    def duration_s(self) -> float:
        return len(self.samples) / self.rate_hz


def default_cache_dir() -> Path:
    """``$AVRIG_CACHE/speech`` when that variable is set, else ``~/.cache/avrig/speech``."""
    root = os.environ.get("AVRIG_CACHE")
    return Path(root) / "speech" if root else Path.home() / ".cache" / "avrig" / "speech"


ESPEAK_PREFIX = "espeak:"
_ESPEAK_HINT = "sudo apt-get install espeak-ng"
_ESPEAK_PAD_S = 0.05
# espeak-ng's English phonemes (its phsource/ph_english names) -> Festival's US radio phones.
ESPEAK_TO_RADIO: dict[str, str] = {
    "p": "p", "b": "b", "t": "t", "d": "d", "k": "k", "g": "g", "f": "f", "v": "v",
    "T": "th", "D": "dh", "s": "s", "z": "z", "S": "sh", "Z": "zh", "tS": "ch", "dZ": "jh",
    "h": "hh", "m": "m", "n": "n", "N": "ng", "l": "l", "r": "r", "w": "w", "j": "y",
    "t#": "dx", "t[": "t", "d#": "dx", "?": "t", "x": "k", "C": "hh", "r-": "r", "l/": "l",
    "n-": "en", "m-": "em", "l-": "el", "z/": "z", "s2": "s", "W": "w",
    "a": "ae", "aa": "aa", "A:": "aa", "A@": "aa", "A": "aa", "a#": "ax", "aI": "ay",
    "aI@": "ay", "aI3": "ay", "aU": "aw", "aU@": "aw", "E": "eh", "e@": "eh", "eI": "ey",
    "e": "eh", "I": "ih", "I2": "ih", "I#": "ih", "i": "iy", "i:": "iy", "i@": "ih",
    "i@3": "ih", "0": "aa", "O:": "ao", "O": "ao", "O@": "ao", "o@": "ao", "OI": "oy",
    "oU": "ow", "o": "ow", "u:": "uw", "u": "uw", "U": "uh", "U@": "uh", "V": "ah",
    "@": "ax", "@2": "ax", "@5": "ax", "@-": "ax", "3": "er", "3:": "er", "@L": "el",
}  # fmt: skip


def is_voice(name: str) -> bool:
    """Whether ``name`` names a voice here (a Festival key or an ``espeak:`` name)."""
    return name in VOICES or (name.startswith(ESPEAK_PREFIX) and len(name) > len(ESPEAK_PREFIX))


def radio_phone(espeak_phoneme: str) -> str:
    """An espeak-ng phoneme name as a Festival phone (``pau`` for its pauses)."""
    name = espeak_phoneme.strip("',%=")
    if not name or name.startswith("_"):
        return SILENCE_LABEL
    if name in ESPEAK_TO_RADIO:
        return ESPEAK_TO_RADIO[name]
    base = name.rstrip("#:-/;!2345")
    return ESPEAK_TO_RADIO.get(base, "ax" if base[:1] in "aeiouAEIOU03@V" else base.lower())


@lru_cache(maxsize=1)
def _espeak_data_dir() -> Path:
    for d in (Path("/usr/lib/x86_64-linux-gnu/espeak-ng-data"), Path("/usr/share/espeak-ng-data"),
              *Path("/usr/lib").glob("*/espeak-ng-data")):  # fmt: skip
        if (d / "voices").is_dir():
            return d
    raise MissingBackend("espeak-ng", hint=_ESPEAK_HINT)


@lru_cache(maxsize=1)
def espeak_voices() -> tuple[str, ...]:
    """Every English espeak-ng voice with every variant (``espeak:<lang>+<variant>``), and
    each language's own voice (``espeak:<lang>``).

    Raises:
        MissingBackend: espeak-ng is not installed.
    """
    exe = shutil.which("espeak-ng")
    if exe is None:
        raise MissingBackend("espeak-ng", hint=_ESPEAK_HINT)
    out = subprocess.run([exe, "--voices=en"], capture_output=True, text=True, timeout=30,
                         check=False).stdout  # fmt: skip
    langs = sorted({ln.split()[1] for ln in out.splitlines()[1:]
                    if len(ln.split()) >= 5 and ln.split()[4].startswith("gmw/")})  # fmt: skip
    variants = sorted(
        p.name for p in (_espeak_data_dir() / "voices" / "!v").iterdir() if p.is_file()
    )
    return tuple(
        f"{ESPEAK_PREFIX}{lang}{'+' + v if v else ''}" for lang in langs for v in ("", *variants)
    )


class _Espeak:
    """libespeak-ng in this process: synchronous synthesis with phoneme events (one at a time)."""

    _lock = threading.Lock()
    _lib: Any = None
    rate_hz: int = 22_050
    version: str = ""

    @classmethod
    def synth(cls, text: str, voice: str) -> tuple[np.ndarray, int, list[tuple[int, str]]]:
        import ctypes

        class _Id(ctypes.Union):
            _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p),
                        ("string", ctypes.c_char * 8)]  # fmt: skip

        class _Event(ctypes.Structure):
            _fields_ = [("type", ctypes.c_int), ("unique_identifier", ctypes.c_uint),
                        ("text_position", ctypes.c_int), ("length", ctypes.c_int),
                        ("audio_position", ctypes.c_int), ("sample", ctypes.c_int),
                        ("user_data", ctypes.c_void_p), ("id", _Id)]  # fmt: skip

        callback_t = ctypes.CFUNCTYPE(
            ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event)
        )
        chunks: list[np.ndarray] = []
        events: list[tuple[int, str]] = []

        def on_audio(wav, n, ev) -> int:  # type: ignore[no-untyped-def]
            if n > 0:
                chunks.append(np.ctypeslib.as_array(wav, (n,)).copy())
            i = 0
            while ev[i].type != 0:  # espeakEVENT_LIST_TERMINATED
                if ev[i].type == 7:  # espeakEVENT_PHONEME: id.string, from sample .sample
                    events.append((int(ev[i].sample), ev[i].id.string.decode("ascii", "replace")))
                i += 1
            return 0

        with cls._lock:
            if cls._lib is None:
                try:
                    lib = ctypes.CDLL("libespeak-ng.so.1")
                except OSError:
                    raise MissingBackend("espeak-ng", hint=_ESPEAK_HINT) from None
                # AUDIO_OUTPUT_SYNCHRONOUS; PHONEME_EVENTS | DONT_EXIT
                cls.rate_hz = int(lib.espeak_Initialize(2, 0, None, 0x8001))
                lib.espeak_Info.restype = ctypes.c_char_p
                cls.version = lib.espeak_Info(None).decode()
                cls._lib = lib
            lib = cls._lib
            keep = callback_t(on_audio)  # referenced until synthesis ends
            lib.espeak_SetSynthCallback(keep)
            lang = voice[len(ESPEAK_PREFIX) :]
            if lib.espeak_SetVoiceByName(lang.encode()) != 0:
                raise ConfigError(f"espeak-ng has no voice {lang!r}.",
                                  hint="Pick one of sim.speech.espeak_voices().")  # fmt: skip
            data = text.encode("utf-8")
            # POS_CHARACTER from 0, espeakCHARS_UTF8; synchronous: returns when all is written
            lib.espeak_Synth(data, len(data) + 1, 0, 1, 0, 1, None, None)
            lib.espeak_Synchronize()
        x = np.concatenate(chunks) if chunks else np.zeros(0, np.int16)
        return x.astype(np.int16), cls.rate_hz, events

    @classmethod
    def version_string(cls) -> str:
        if cls._lib is None:
            cls.synth(".", f"{ESPEAK_PREFIX}en-us")
        return str(cls.version)


def _run_espeak(texts: list[str], voice: str, version: str) -> list[Utterance]:
    out = []
    for text in texts:
        x, rate, events = _Espeak.synth(text, voice)
        if len(x) == 0 or not events:
            raise AvrigError(f"espeak-ng wrote no audio for {text!r} in {voice}.",
                             hint="Try it with `espeak-ng -v LANG+VARIANT` by hand.")  # fmt: skip
        # 50 ms of silence either side, so an utterance starts and ends in a pause as
        # Festival's do (espeak-ng may start its first phoneme at sample 0)
        pad = round(_ESPEAK_PAD_S * RATE_HZ)
        samples = np.concatenate([np.zeros(pad, np.int16), _resample(x, rate, RATE_HZ),
                                  np.zeros(pad, np.int16)])  # fmt: skip
        starts = [(0.0, SILENCE_LABEL)] + [
            (_ESPEAK_PAD_S + k / rate, radio_phone(name)) for k, name in events
        ]
        ends = [(starts[i + 1][0], lab) for i, (_, lab) in enumerate(starts[:-1])]
        ends.append((len(samples) / RATE_HZ - _ESPEAK_PAD_S, starts[-1][1]))
        ends.append((len(samples) / RATE_HZ, SILENCE_LABEL))
        merged: list[tuple[float, str]] = []
        for end, lab in ends:  # adjacent pauses are one pause
            if merged and lab == SILENCE_LABEL and merged[-1][1] == SILENCE_LABEL:
                merged[-1] = (end, lab)
            else:
                merged.append((end, lab))
        samples, phones = _tile(samples, merged)
        out.append(Utterance(text, voice, samples, phones, source_rate_hz=rate,
                             festival_version=version))  # fmt: skip
    return out


def _festival_binary() -> str:
    path = shutil.which("festival")
    if path is None:
        raise MissingBackend("festival", hint=_INSTALL_HINT)
    return path


@lru_cache(maxsize=1)
def festival_version() -> str:
    """Festival's version line (part of the cache key); run once per process.

    Raises:
        MissingBackend: festival is not on PATH.
    """
    out = subprocess.run(
        [_festival_binary(), "--version"], capture_output=True, text=True, timeout=30, check=False
    )
    return (out.stdout or out.stderr).strip()


def cache_key(text: str, voice: str, version: str) -> str:
    """Hex digest naming the cache entry of one sentence in one voice and festival build."""
    payload = "\x1f".join((str(_CACHE_FORMAT), version, voice, text))
    return hashlib.sha256(payload.encode("utf-8")).hexdigest()[:32]


def synthesize(text: str, voice: str = "kal", cache_dir: Path | str | None = None) -> Utterance:
    """One sentence; see :func:`synthesize_many`.

    Raises:
        MissingBackend: festival or the voice is not installed.
        ConfigError: unknown voice or empty text.
    """
    return synthesize_many([text], voice=voice, cache_dir=cache_dir)[0]


def synthesize_many(
    texts: Sequence[str], voice: str = "kal", cache_dir: Path | str | None = None
) -> list[Utterance]:
    """Synthesise sentences (cached), running one festival process for all cache misses.

    Args:
        texts: sentences in plain English; Festival normalises numbers and punctuation.
        voice: a key of :data:`VOICES` or an espeak-ng voice (:func:`espeak_voices`).
        cache_dir: where entries live; default :func:`default_cache_dir`.

    Raises:
        MissingBackend: festival, or the voice's package, is not installed.
        ConfigError: unknown voice or an empty sentence.
        AvrigError: festival ran but wrote no output (its stderr is in the message).
    """
    if not is_voice(voice):
        raise ConfigError(
            f"unknown voice {voice!r}.",
            hint=f"Use one of {sorted(VOICES)} or an espeak-ng voice (sim.speech.espeak_voices()).",
        )
    for text in texts:
        if not text.strip():
            raise ConfigError("cannot synthesise an empty sentence.", hint="Pass some words.")
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    espeak = voice.startswith(ESPEAK_PREFIX)
    version = _Espeak.version_string() if espeak else festival_version()
    results: dict[int, Utterance] = {}
    missing: list[int] = []
    for i, text in enumerate(texts):
        entry = cache / f"{cache_key(text, voice, version)}.npz"
        if entry.is_file():
            results[i] = _load(entry, text, voice, version)
        else:
            missing.append(i)
    if missing:
        unique = list(dict.fromkeys(texts[i] for i in missing))
        run = _run_espeak if espeak else _run_festival
        fresh = dict(zip(unique, run(unique, voice, version), strict=True))
        cache.mkdir(parents=True, exist_ok=True)
        for text, utt in fresh.items():
            _store(cache / f"{cache_key(text, voice, version)}.npz", utt)
        for i in missing:
            results[i] = fresh[texts[i]]
    return [results[i] for i in range(len(texts))]


def _scheme_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _run_festival(texts: list[str], voice: str, version: str) -> list[Utterance]:
    binary = _festival_binary()
    with tempfile.TemporaryDirectory(prefix="avrig-festival-") as tmp:
        work = Path(tmp)
        lines = [f"({VOICES[voice]})"]
        for i, text in enumerate(texts):
            lines += [
                f"(set! u (Utterance Text {_scheme_string(text)}))",
                "(utt.synth u)",
                f"(utt.save.wave u {_scheme_string(str(work / f'{i}.wav'))} 'riff)",
                f"(utt.save.segs u {_scheme_string(str(work / f'{i}.segs'))})",
            ]
        script = work / "synth.scm"
        script.write_text("\n".join(lines) + "\n", encoding="utf-8")
        proc = subprocess.run(
            [binary, "--batch", str(script)],
            capture_output=True,
            text=True,
            timeout=60 + 10 * len(texts),
            check=False,
        )
        out: list[Utterance] = []
        for i, text in enumerate(texts):
            wav_path, segs_path = work / f"{i}.wav", work / f"{i}.segs"
            if not (wav_path.is_file() and segs_path.is_file()):
                err = (proc.stderr + proc.stdout).strip()[-400:]
                if "unbound variable" in err and VOICES[voice] in err:
                    raise MissingBackend(
                        f"festival voice {VOICES[voice]}",
                        hint=f"sudo apt-get install {_VOICE_PACKAGES[voice]}",
                    )
                raise AvrigError(
                    f"festival wrote no audio for {text!r} (exit {proc.returncode}): {err}",
                    hint="Run the sentence through `festival --tts` by hand to see why.",
                )
            samples, source_rate = _read_wav(wav_path)
            samples = _resample(samples, source_rate, RATE_HZ)
            ends = _parse_segs(segs_path.read_text(encoding="utf-8"))
            samples, phones = _tile(samples, ends)
            out.append(
                Utterance(
                    text=text,
                    voice=voice,
                    samples=samples,
                    phones=phones,
                    source_rate_hz=source_rate,
                    festival_version=version,
                )
            )
        return out


def _read_wav(path: Path) -> tuple[np.ndarray, int]:
    with wave.open(str(path), "rb") as w:
        if w.getsampwidth() != 2:
            raise AvrigError(
                f"festival wrote {8 * w.getsampwidth()}-bit audio, expected 16-bit.",
                hint="Check the voice's configuration.",
            )
        data = np.frombuffer(w.readframes(w.getnframes()), dtype="<i2")
        channels = w.getnchannels()
        if channels > 1:
            data = data.reshape(-1, channels).mean(axis=1).round().astype(np.int16)
        return data.astype(np.int16), w.getframerate()


def _resample(samples: np.ndarray, from_hz: int, to_hz: int) -> np.ndarray:
    if from_hz == to_hz:
        return samples
    from scipy.signal import resample_poly

    g = gcd(from_hz, to_hz)
    y = resample_poly(samples.astype(np.float64), to_hz // g, from_hz // g)
    return np.clip(np.round(y), -32768, 32767).astype(np.int16)


def _parse_segs(text: str) -> list[tuple[float, str]]:
    """Festival's segs file: a header up to a ``#`` line, then ``END_S 100 LABEL`` lines."""
    lines = text.splitlines()
    try:
        body = lines[lines.index("#") + 1 :]
    except ValueError:
        body = lines
    ends: list[tuple[float, str]] = []
    for line in body:
        parts = line.split()
        if len(parts) >= 3:
            ends.append((float(parts[0]), parts[2]))
    if not ends:
        raise AvrigError("festival wrote no phone segments.", hint="Check the sentence's text.")
    return ends


def _tile(
    samples: np.ndarray, ends: list[tuple[float, str]]
) -> tuple[np.ndarray, tuple[Phone, ...]]:
    """Phones tiling [0, duration]; audio padded with silence if festival's is shorter."""
    last_end = ends[-1][0]
    n_needed = int(np.ceil(last_end * RATE_HZ))
    if len(samples) < n_needed:
        samples = np.concatenate([samples, np.zeros(n_needed - len(samples), np.int16)])
    duration_s = len(samples) / RATE_HZ
    phones: list[Phone] = []
    start = 0.0
    for k, (end, label) in enumerate(ends):
        end = duration_s if k == len(ends) - 1 else min(end, duration_s)
        if end > start:
            phones.append(Phone(start, end, label))
            start = end
    return samples, tuple(phones)


# A /p b/ burst: the steepest rise of the high-band (> 2 kHz) energy in 2 ms, searched from 30%
# into the stop's segment to 25 ms past its end (voiced /b/ releases can fall just after it).
_BURST_BAND_HZ = 2000.0
_BURST_HOP_S = 0.00025
_BURST_RISE_S = 0.002
_BURST_MIN_RISE_DB = 10.0
BURST_PHONES = frozenset({"p", "b"})


def bilabial_bursts_s(
    samples: np.ndarray, phones: Sequence[Phone], rate_hz: int = RATE_HZ
) -> np.ndarray:
    """The release burst of each /p b/ in the audio (seconds from sample 0), NaN elsewhere.

    The burst is the onset of the transient when the lips part: the instant of the steepest
    rise of the energy above 2 kHz (2 ms windows on a 0.25 ms grid) within the stop's segment
    (from 30% into it) or the first 25 ms after it. A rise under 10 dB is no burst (an
    unreleased or fully voiced stop): NaN.
    """
    from scipy.signal import butter, sosfiltfilt

    out = np.full(len(phones), np.nan)
    wanted = [k for k, p in enumerate(phones) if p.label in BURST_PHONES]
    if not wanted or len(samples) < 64:
        return out
    sos = butter(4, _BURST_BAND_HZ, "highpass", fs=rate_hz, output="sos")
    y = sosfiltfilt(sos, np.asarray(samples, dtype=np.float64))
    hop = max(1, round(_BURST_HOP_S * rate_hz))
    win = max(1, round(_BURST_RISE_S * rate_hz))
    # energy of the 2 ms window starting at each grid point, in dB
    c = np.concatenate([[0.0], np.cumsum(y * y)])
    starts = np.arange(0, len(y) - win, hop)
    level_db = 10.0 * np.log10((c[starts + win] - c[starts]) / win + 1.0)
    lag = win // hop  # compare each window with the one just before it
    for k in wanted:
        p = phones[k]
        a = int((p.start_s + 0.3 * (p.end_s - p.start_s)) * rate_hz / hop)
        b = min(int((p.end_s + 0.025) * rate_hz / hop), len(level_db) - 1)
        a = max(a, lag)
        if b - a < 4:
            continue
        rise = level_db[a:b] - level_db[a - lag : b - lag]
        i = int(np.argmax(rise))
        if rise[i] >= _BURST_MIN_RISE_DB:
            out[k] = (starts[a + i]) / rate_hz  # the window that starts the rise
    return out


# Sealed lips radiate only what passes through the cheeks and the throat: the voice bar's hum
# under a few hundred Hz. The diphone synthesiser does not know where the sim's lips part; its
# /b/ often sounds its vowel's formants 10-40 ms before the steepest rise it is pinned to.
_SEAL_SPLIT_HZ = 500.0
_SEAL_GAIN = 10.0 ** (-30.0 / 20.0)  # what is left above the split while sealed
_SEAL_BAR_GAIN = 10.0 ** (-15.0 / 20.0)  # and under it: a voice bar, well under its vowel
_SEAL_IN_S = 0.003  # the closing ramp at the stop's start
_SEAL_OUT_S = 0.0005  # the opening ramp, ending at the burst


def seal_bilabials(
    samples: np.ndarray, phones: Sequence[Phone], bursts_s: np.ndarray,
    rate_hz: int = RATE_HZ,
) -> np.ndarray:  # fmt: skip
    """The audio as a sealed mouth lets it out: over each /p b/ with a burst, from its
    segment's start to the burst, the band above 500 Hz is 30 dB down and the band under it
    15 dB (ramps of 3 ms in, 0.5 ms out, ending at the burst): no formant sounds while the
    lips are closed, a voiced /b/ keeps only a voice bar (the hum through the throat's walls,
    well under its vowel), and the sound returns at the instant they part. int16, the same
    length; samples outside those spans are unchanged."""
    from scipy.signal import butter, sosfiltfilt

    spans = [(p.start_s, float(b)) for p, b in zip(phones, bursts_s, strict=True)
             if not np.isnan(b) and b > p.start_s]  # fmt: skip
    if not spans or len(samples) < 64:
        return samples
    x = np.asarray(samples, dtype=np.float64)
    low = sosfiltfilt(butter(4, _SEAL_SPLIT_HZ, "lowpass", fs=rate_hz, output="sos"), x)
    opened = np.ones(len(x))
    n_in, n_out = round(_SEAL_IN_S * rate_hz), round(_SEAL_OUT_S * rate_hz)
    for a_s, b_s in spans:
        a, b = round(a_s * rate_hz), min(round(b_s * rate_hz), len(x))
        if b - a <= n_in + n_out:
            continue
        ramp = np.ones(b - a)
        ramp[n_in:-n_out] = 0.0
        ramp[:n_in] = 1.0 - 0.5 * (1.0 - np.cos(np.linspace(0, np.pi, n_in)))
        ramp[-n_out:] = np.linspace(0.0, 1.0, n_out)
        opened[a:b] = np.minimum(opened[a:b], ramp)
    high_gain = _SEAL_GAIN + (1.0 - _SEAL_GAIN) * opened
    low_gain = _SEAL_BAR_GAIN + (1.0 - _SEAL_BAR_GAIN) * opened
    out = low * low_gain + (x - low) * high_gain
    return np.clip(np.round(out), -32768, 32767).astype(np.int16)


@dataclass(frozen=True)
class VoiceShift:
    """A take's change of the voice: pitch (semitones, on the median), vocal-tract length
    (formant ratio, > 1 = shorter tract, higher formants) and tempo (> 1 = faster)."""

    pitch_st: float = 0.0
    formant_ratio: float = 1.0
    tempo: float = 1.0

    def __post_init__(self) -> None:
        if not (-12 <= self.pitch_st <= 12 and 0.7 <= self.formant_ratio <= 1.4
                and 0.6 <= self.tempo <= 1.6):  # fmt: skip
            raise ConfigError(
                f"VoiceShift {self}.",
                hint="Use pitch -12..12 st, formants 0.7..1.4, tempo 0.6..1.6.",
            )

    @property
    def identity(self) -> bool:
        return self.pitch_st == 0.0 and self.formant_ratio == 1.0 and self.tempo == 1.0


def shift_voice(
    utt: Utterance, shift: VoiceShift, cache_dir: Path | str | None = None
) -> Utterance:
    """The utterance in a shifted voice (cached), by Praat's "Change gender" (PSOLA with a
    formant shift, through parselmouth): every time scales by ``1 / tempo`` exactly (a
    constant duration factor), so the phones are the original ones scaled.

    Raises:
        MissingBackend: parselmouth is not installed.
    """
    if shift.identity:
        return utt
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = cache_key(f"{utt.text}\x1e{shift.pitch_st:.4f} {shift.formant_ratio:.4f} {shift.tempo:.4f}",
                    utt.voice, utt.festival_version)  # fmt: skip
    entry = cache / f"shift-{key}.npz"
    if entry.is_file():
        return _load(entry, utt.text, utt.voice, utt.festival_version)
    try:
        import parselmouth
        from parselmouth.praat import call
    except ImportError:
        raise MissingBackend("parselmouth", hint="pip install praat-parselmouth") from None
    snd = parselmouth.Sound(utt.samples.astype(np.float64) / 32768.0, float(utt.rate_hz))
    pitch = call(snd, "To Pitch", 0.0, 75.0, 600.0)
    median = call(pitch, "Get quantile", 0.0, 0.0, 0.5, "Hertz")
    new_median = 0.0 if not np.isfinite(median) else median * 2 ** (shift.pitch_st / 12)
    out = call(snd, "Change gender", 75.0, 600.0, shift.formant_ratio, new_median, 1.0,
               1.0 / shift.tempo)  # fmt: skip
    y = np.asarray(out.values[0], dtype=np.float64) * 32768.0
    if float(out.sampling_frequency) != utt.rate_hz:
        y = _resample(np.clip(np.round(y), -32768, 32767).astype(np.int16),
                      round(out.sampling_frequency), utt.rate_hz).astype(np.float64)  # fmt: skip
    peak = float(np.max(np.abs(y))) if len(y) else 0.0
    if peak > 32767:
        y *= 32767 / peak
    ends = [(p.end_s / shift.tempo, p.label) for p in utt.phones]
    samples, phones = _tile(np.round(y).astype(np.int16), ends)
    res = Utterance(utt.text, utt.voice, samples, phones, source_rate_hz=utt.source_rate_hz,
                    festival_version=utt.festival_version)  # fmt: skip
    cache.mkdir(parents=True, exist_ok=True)
    _store(entry, res)
    return res


def _store(path: Path, utt: Utterance) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".npz")
    os.close(fd)
    try:
        np.savez(
            tmp,
            samples=utt.samples,
            starts_s=np.array([p.start_s for p in utt.phones]),
            ends_s=np.array([p.end_s for p in utt.phones]),
            labels=np.array([p.label for p in utt.phones]),
            source_rate_hz=np.int64(utt.source_rate_hz),
        )
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load(path: Path, text: str, voice: str, version: str) -> Utterance:
    with np.load(path, allow_pickle=False) as z:
        phones = tuple(
            Phone(float(s), float(e), str(lab))
            for s, e, lab in zip(z["starts_s"], z["ends_s"], z["labels"], strict=True)
        )
        return Utterance(
            text=text,
            voice=voice,
            samples=z["samples"].astype(np.int16),
            phones=phones,
            source_rate_hz=int(z["source_rate_hz"]),
            festival_version=version,
            from_cache=True,
        )
