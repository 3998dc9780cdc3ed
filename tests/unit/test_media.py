"""`avrig animate` on files the tests make: colour and sound aligned by the container's
timestamps (a sound delayed in its container lands where it is heard), a sound file alone
(espeak-ng, Festival) drives the audio-only mode, and every output (CSV, JSON lines, labels
MCAP, the rendered MP4 with its sound) holds one record per frame at the frame's time."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from inference.media import AnimateConfig, Animator, MediaError, animate, probe, read_sound

FFMPEG = shutil.which("ffmpeg")
pytestmark = pytest.mark.skipif(FFMPEG is None, reason="needs ffmpeg to make the test media")
BURST_S, DELAY_S = 1.0, 0.25  # a 1 kHz burst 1.0 s into the sound; the sound starts 0.25 s in


def ffmpeg(*args: str) -> None:
    subprocess.run([FFMPEG, "-loglevel", "error", "-y", *args], check=True, timeout=120)


@pytest.fixture(scope="module")
def delayed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 s of 30 fps test pattern; its sound (silence and a burst) starts 0.25 s late."""
    out = tmp_path_factory.mktemp("media") / "delayed.mkv"
    tone = f"if(between(t,{BURST_S},{BURST_S + 0.1}),0.8*sin(2*PI*1000*t),0)"
    ffmpeg("-f", "lavfi", "-i", "testsrc=size=160x120:rate=30:duration=2",
           "-itsoffset", str(DELAY_S), "-f", "lavfi", "-i", f"aevalsrc='{tone}':s=16000:d=1.7",
           "-c:v", "mjpeg", "-c:a", "pcm_s16le", str(out))  # fmt: skip
    return out


def test_sound_and_pictures_are_aligned_by_the_containers_timestamps(
    delayed: Path, model: Path
) -> None:
    from inference.live import LiveConfig, load_model
    from inference.media import video_frames

    info = probe(delayed)
    assert (info.kind, info.width, info.height, info.has_audio) == ("video", 160, 120, True)
    sound = read_sound(delayed)
    assert sound is not None and sound.t0_ns == pytest.approx(DELAY_S * 1e9, abs=2e6)
    animator = Animator(AnimateConfig(delayed, model), load_model(LiveConfig(model)), sound)
    try:
        times = [t for _, t in video_frames(delayed)]
        loud = []
        for t in times:
            w = animator.window(t)
            # the window's newest log-mel frame: loud once the burst is heard
            loud.append(w is not None and float(w[-1].max()) > -5.0)
    finally:
        animator.close()
    # the pictures' own PTS (Matroska counts in ms), not index / fps
    assert times[:3] == [0, 33_000_000, 67_000_000]
    first_loud = times[loud.index(True)] / 1e9
    # heard at 0.25 s (the container delay) + 1.0 s; an index/fps alignment would say 1.0 s
    assert first_loud == pytest.approx(DELAY_S + BURST_S, abs=0.045)
    assert not any(loud[: times.index(min(times, key=lambda x: abs(x - 1.2e9)))])


def test_frames_before_the_sound_go_in_video_only(
    delayed: Path, model: Path, tmp_path: Path
) -> None:
    from inference.outputs import JsonlConfig, JsonlWriter

    with JsonlWriter(JsonlConfig(tmp_path / "f.jsonl")) as out:
        result = animate(AnimateConfig(delayed, model), [out])
    rows = [json.loads(x) for x in (tmp_path / "f.jsonl").read_text().splitlines()]
    assert result.n_frames == len(rows) == 60
    # no sound before 0.25 s (+ the causal window's 100 ms of past): no audio input
    early = [r for r in rows if r["t_host_ns"] < (DELAY_S + 0.1) * 1e9]
    late = [r for r in rows if (DELAY_S + 0.15) * 1e9 < r["t_host_ns"] < 1.9e9]
    assert early and all(not r["audio_ok"] for r in early)
    assert late and all(r["audio_ok"] for r in late)
    assert result.n_audio_missing == sum(not r["audio_ok"] for r in rows)


class Keep:
    def __init__(self) -> None:
        self.frames: list = []

    def send(self, f: object) -> None:
        self.frames.append(f)


def _speech(tmp: Path, tool: str) -> Path:
    text = "The quick brown fox jumps over the lazy dog, and then it says hello."
    out = tmp / f"{tool}.wav"
    if tool == "espeak-ng":
        subprocess.run(["espeak-ng", "-w", str(out), text], check=True, timeout=60)
    else:
        subprocess.run(["text2wave", "-o", str(out)], input=text.encode(), check=True, timeout=60)
    return out


@pytest.mark.parametrize("tool", ["espeak-ng", "text2wave"])
def test_a_sound_file_drives_the_audio_only_mode(tool: str, model: Path, tmp_path: Path) -> None:
    if shutil.which(tool) is None:
        pytest.skip(f"needs {tool}")
    wav = _speech(tmp_path, tool)
    silence = tmp_path / "silence.wav"
    ffmpeg("-f", "lavfi", "-i", "anullsrc=r=16000:cl=mono", "-t", "2", str(silence))
    results = {}
    for name, path in (("speech", wav), ("silence", silence)):
        keep = Keep()
        r = animate(AnimateConfig(path, model, fps=30.0), [keep])
        results[name] = (r, keep.frames)
    r, frames = results["speech"]
    sound = read_sound(wav)
    assert sound is not None
    assert r.info.kind == "sound" and r.n_frames == int(sound.duration_ns * 30 // 10**9)
    t = np.array([f.t_host_ns for f in frames])
    np.testing.assert_array_equal(t, np.round(np.arange(len(t)) * 1e9 / 30).astype(np.int64))
    assert all(not f.video_ok for f in frames), "no pictures: never video"
    after = [f for f in frames if f.t_host_ns > 0.15e9]
    assert after and all(f.modalities == "audio" for f in after)
    assert after[0].confidence == pytest.approx(15.5 / 52)
    # the face follows the sound: speech moves the mouth, silence leaves it still
    jaw_speech = np.array([f.blendshapes[17] for f in after])
    jaw_silence = np.array(
        [f.blendshapes[17] for f in results["silence"][1] if f.t_host_ns > 0.5e9]
    )
    assert np.ptp(jaw_speech) > 10 * max(np.ptp(jaw_silence), 1e-6)


def test_every_output_has_one_record_per_frame_at_its_time(
    delayed: Path, model: Path, tmp_path: Path
) -> None:
    import av

    from avrig.cli import main
    from fitting.labels import read_labels

    out = {k: tmp_path / f"o.{k}" for k in ("csv", "jsonl", "labels.mcap", "mp4")}
    code = main(["animate", str(delayed), "--model", str(model), "--csv", str(out["csv"]),
                 "--jsonl", str(out["jsonl"]), "--labels", str(out["labels.mcap"]),
                 "--render", str(out["mp4"]), "--no-progress"])  # fmt: skip
    assert code == 0
    rows = [json.loads(x) for x in out["jsonl"].read_text().splitlines()]
    with open(out["csv"], newline="") as f:
        table = list(csv.reader(f))
    labels = read_labels(out["labels.mcap"])
    assert len(rows) == len(table) - 1 == len(labels.t_host_ns) == 60
    np.testing.assert_array_equal(labels.t_host_ns, [r["t_host_ns"] for r in rows])
    np.testing.assert_allclose(
        labels.blendshapes[:, 17], [r["blendshapes"]["jawOpen"] for r in rows], atol=1e-6
    )
    assert table[0][-2:] == ["Confidence", "Modalities"]
    assert [row[-1] for row in table[1:]] == [r["modalities"] for r in rows]
    with av.open(str(out["mp4"])) as c:
        v, a = c.streams.video[0], c.streams.audio[0]
        assert (v.codec_context.width, v.codec_context.height) == (480 + 360, 360)
        n_pictures = sum(1 for _ in c.decode(v))
    assert n_pictures == 60
    with av.open(str(out["mp4"])) as c:
        a = c.streams.audio[0]
        first = next(c.decode(a))
        n_samples = first.samples + sum(fr.samples for fr in c.decode(a))
    assert n_samples / 16_000 == pytest.approx(1.7, abs=0.1), "the sound is in the render"


def test_bad_input_is_a_clear_error(
    tmp_path: Path, model: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from avrig.cli import main

    with pytest.raises(MediaError, match="No media file"):
        probe(tmp_path / "none.mp4")
    text = tmp_path / "notes.mp4"
    text.write_text("not a video")
    with pytest.raises(MediaError, match="not a media file"):
        probe(text)
    assert (
        main(["animate", str(text), "--model", str(model), "--csv", str(tmp_path / "x.csv")]) == 2
    )
    assert "not a media file" in capsys.readouterr().err
    assert main(["animate", str(text), "--model", str(model)]) == 2
    assert "no output given" in capsys.readouterr().err
