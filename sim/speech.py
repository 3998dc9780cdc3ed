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

Results are cached on disk, keyed by (text, voice, festival version), so CI and the demo
synthesise each sentence once. A cache file is written to a temporary name and renamed, so
concurrent runs never read a half-written entry.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import wave
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from math import gcd
from pathlib import Path
from typing import NamedTuple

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
        voice: ``"kal"`` or ``"slt"`` (see :data:`VOICES`).
        cache_dir: where entries live; default :func:`default_cache_dir`.

    Raises:
        MissingBackend: festival, or the voice's package, is not installed.
        ConfigError: unknown voice or an empty sentence.
        AvrigError: festival ran but wrote no output (its stderr is in the message).
    """
    if voice not in VOICES:
        raise ConfigError(f"unknown voice {voice!r}.", hint=f"Use one of {sorted(VOICES)}.")
    for text in texts:
        if not text.strip():
            raise ConfigError("cannot synthesise an empty sentence.", hint="Pass some words.")
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    version = festival_version()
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
        fresh = dict(zip(unique, _run_festival(unique, voice, version), strict=True))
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
