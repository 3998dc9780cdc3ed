"""The sim config file: defaults, overrides, and clear errors for bad input."""

from __future__ import annotations

from pathlib import Path

import pytest

from capture.errors import ConfigError
from sim.config import SimConfig, load_sim_config


def test_defaults_without_a_file() -> None:
    cfg = load_sim_config()
    assert cfg == SimConfig()
    assert cfg.pacing == "virtual" and cfg.camera.rgb_fps == 60.0 and cfg.camera.depth_fps == 30.0
    assert cfg.speech.lead_ms == 80.0 and cfg.mic.rate_hz == 16_000
    assert cfg.camera.depth_every == 2


def test_every_documented_key_is_read(tmp_path: Path) -> None:
    f = tmp_path / "sim.toml"
    f.write_text(
        """
seed = 7
pacing = "realtime"
[subject]
seed = 3
[speech]
voice = "slt"
lead_ms = 60
snr_db = 20
[camera]
drift_ppm = -300
jitter_ms = 2
latency_ms = 30
drop_rate = 0.005
[mic]
drift_ppm = 250
jitter_ms = 2
latency_ms = 40
[video]
condition = "occluded"
"""
    )
    cfg = load_sim_config(f)
    assert (cfg.seed, cfg.pacing, cfg.subject.seed) == (7, "realtime", 3)
    assert (cfg.speech.voice, cfg.speech.lead_ms, cfg.speech.snr_db) == ("slt", 60.0, 20.0)
    assert (cfg.camera.drift_ppm, cfg.camera.jitter_ms, cfg.camera.latency_ms) == (
        -300.0,
        2.0,
        30.0,
    )
    assert cfg.camera.drop_rate == 0.005
    assert (cfg.mic.drift_ppm, cfg.mic.jitter_ms, cfg.mic.latency_ms) == (250.0, 2.0, 40.0)
    assert cfg.video.condition == "occluded"


def test_overrides_by_dotted_key() -> None:
    cfg = load_sim_config(None, **{"camera.drift_ppm": 12.0, "seed": 4})
    assert cfg.camera.drift_ppm == 12.0 and cfg.seed == 4
    assert cfg.mic == SimConfig().mic


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("[camera]\ndrfit_ppm = 3\n", "camera.drfit_ppm"),
        ("pacing = 'fast'\n", "pacing"),
        ("[video]\ncondition = 'foggy'\n", "video.condition"),
        ("[speech]\nvoice = 3\n", "speech.voice"),
        ("[camera]\ndepth_fps = 25\n", "camera.depth_fps"),
        ("camera = 3\n", "[camera]"),
        ("seed = [\n", "not valid TOML"),
    ],
)
def test_bad_values_name_the_key(tmp_path: Path, text: str, names: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_sim_config(f)
    assert names in str(e.value)
    assert e.value.hint


def test_missing_file_says_which(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_sim_config(tmp_path / "nope.toml")


def test_reset_and_unplug_keys_default_to_never_and_are_checked(tmp_path: Path) -> None:
    cfg = SimConfig()
    assert (cfg.camera.reset_at_s, cfg.camera.reset_outage_s) == (0.0, 1.5)
    assert (cfg.mic.unplug_at_s, cfg.mic.unplug_s) == (0.0, 1.0)
    f = tmp_path / "sim.toml"
    f.write_text("duration_s = 20\n[camera]\nreset_at_s = 5\nreset_outage_s = 2\n"
                 "[mic]\nunplug_at_s = 9.5\nunplug_s = 0.5\n")  # fmt: skip
    cfg = load_sim_config(f)
    assert (cfg.camera.reset_at_s, cfg.camera.reset_outage_s) == (5.0, 2.0)
    assert (cfg.mic.unplug_at_s, cfg.mic.unplug_s) == (9.5, 0.5)
    for text, key in (
        ("[camera]\nreset_at_s = 0.1\n", "camera.reset_at_s"),
        ("[camera]\nreset_outage_s = 0\n", "camera.reset_outage_s"),
        ("duration_s = 5\n[camera]\nreset_at_s = 4.5\n", "camera.reset_at_s"),
        ("duration_s = 5\n[mic]\nunplug_at_s = 4.5\n", "mic.unplug_at_s"),
        ("[mic]\nunplug_s = 100\n", "mic.unplug_s"),
    ):
        f.write_text(text)
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            load_sim_config(f)


def test_speech_and_behaviour_keys_are_read_and_checked(tmp_path: Path) -> None:
    f = tmp_path / "sim.toml"
    f.write_text(
        """
[speech]
voice = "espeak:en-gb-x-rp+f2"
lead_jitter = 0.1
jaw_gain_min = 0.6
jaw_gain_max = 1.4
utterance_gain_sd = 0.05
pitch_sd_st = 0
rt60_max_s = 0.8
mic_colour = false
[behaviour]
emotion_p = 1.0
mouth_actions_per_min = 12
enroll_reaction_max_s = 1.0
enroll_tremor = 0.0
"""
    )
    cfg = load_sim_config(f)
    assert cfg.speech.voice == "espeak:en-gb-x-rp+f2" and cfg.speech.jaw_gain_max == 1.4
    assert cfg.speech.rt60_max_s == 0.8 and cfg.speech.mic_colour is False
    assert cfg.behaviour.emotion_p == 1.0 and cfg.behaviour.mouth_actions_per_min == 12.0
    assert cfg.behaviour.enroll_reaction_max_s == 1.0 and cfg.behaviour.enroll_tremor == 0.0
    for text, key in (
        ("[speech]\njaw_gain_min = 1.6\njaw_gain_max = 1.2\n", "speech.jaw_gain"),
        ("[speech]\nvoice = \"robot\"\n", "speech.voice"),
        ("[behaviour]\nemotion_p = 2.0\n", "behaviour.emotion_p"),
        ("[behaviour]\nenroll_reaction_min_s = 0.9\nenroll_reaction_max_s = 0.5\n",
         "behaviour.enroll_reaction"),
        ("enrollment = []\n", "enrollment"),
    ):  # fmt: skip
        f.write_text(text)
        with pytest.raises(ConfigError, match=key):
            load_sim_config(f)


def test_the_documented_defaults_are_the_defaults() -> None:
    import tomllib

    import sim.config

    doc = sim.config.__doc__ or ""
    body = "\n".join(line.split("  #")[0].rstrip() for line in doc[doc.index("seed = 0"):].splitlines()
                     if line.strip() and not line.strip().startswith("#"))  # fmt: skip
    parsed = tomllib.loads(body)
    assert "jaw_gain_max" in parsed["speech"] and "enroll_tremor" in parsed["behaviour"]
    assert load_sim_config(None) == sim.config._build(SimConfig, parsed)
