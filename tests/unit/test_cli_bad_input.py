"""Every `avrig` command against careless input: a missing path, a folder, an empty file, a
text file named `.mcap`, a truncated take, a garbage model. Each must end in one line on
stderr, ``avrig COMMAND: what happened. What to do next.``, a non-zero exit code and no
traceback. The commands run in-process (``avrig.cli.main``); only the closed pipe needs a
subprocess.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from avrig.cli import main
from tests.unit.test_inspect_export import _write_take

REPO = Path(__file__).resolve().parents[2]
# One line: the command's name, a sentence saying what is wrong, then a next step.
ERROR_LINE = re.compile(r"^avrig [a-z]+: .+[.!?] \S.*[.!?]$")


def _missing(d: Path) -> Path:
    return d / "no-such.mcap"


def _folder(d: Path) -> Path:
    (d / "a-folder.mcap").mkdir()
    return d / "a-folder.mcap"


def _empty(d: Path) -> Path:
    (d / "empty.mcap").write_bytes(b"")
    return d / "empty.mcap"


def _text(d: Path) -> Path:
    (d / "notes.mcap").write_text("these are my notes, not a take\n" * 20)
    return d / "notes.mcap"


def _truncated(d: Path) -> Path:
    whole = d / "whole.mcap"
    _write_take(whole, rgb_start_s=0.0, depth_gap=(9.0, 9.0))
    data = whole.read_bytes()
    (d / "cut.mcap").write_bytes(data[: len(data) // 2])
    return d / "cut.mcap"


def _garbage(d: Path) -> Path:
    (d / "model.onnx").write_bytes(os.urandom(4096))
    return d / "model.onnx"


def _garbage_rig(d: Path) -> Path:
    (d / "rig.npz").write_bytes(os.urandom(2048))
    return d / "rig.npz"


def _garbage_toml(d: Path) -> Path:
    (d / "sim.toml").write_text("[face\nseed = = 3\n")
    return d / "sim.toml"


def _good_take(d: Path) -> Path:
    take = d / "good.mcap"
    _write_take(take, rgb_start_s=0.0, depth_gap=(9.0, 9.0))
    return take


TAKE_INPUTS: dict[str, Callable[[Path], Path]] = {
    "missing": _missing, "folder": _folder, "empty": _empty, "text": _text,
}  # fmt: skip
MODEL_INPUTS: dict[str, Callable[[Path], Path]] = {
    "missing": _missing, "folder": _folder, "empty": _empty, "garbage": _garbage,
}  # fmt: skip

# (name, argv builder from (bad path, tmp dir), the bad inputs it is tried with)
CASES: list[tuple[str, Callable[[Path, Path], list[str]], dict[str, Callable[[Path], Path]]]] = [
    ("inspect", lambda p, d: ["inspect", str(p)], TAKE_INPUTS),
    ("inspect --json", lambda p, d: ["inspect", str(p), "--json"], TAKE_INPUTS),
    ("export", lambda p, d: ["export", str(p), "--mp4", str(d / "o.mp4")],
     {**TAKE_INPUTS, "truncated": _truncated}),
    ("recover", lambda p, d: ["recover", str(p)], TAKE_INPUTS),
    ("label", lambda p, d: ["label", str(p), "--rig", "generic"], TAKE_INPUTS),
    ("label --rig", lambda p, d: ["label", str(_good_take(d)), "--rig", str(p)],
     {**MODEL_INPUTS, "garbage": _garbage_rig}),
    ("dataset build", lambda p, d: ["dataset", "build", str(p), "--out", str(d / "ds"),
                                    "--targets", "truth", "--no-progress"], TAKE_INPUTS),
    ("dataset build --out", lambda p, d: ["dataset", "build", str(_good_take(d)), "--out",
                                          str(p), "--no-progress"], {"text": _text}),
    ("train --data", lambda p, d: ["train", "--data", str(p), "--out", str(d / "run"),
                                   "--steps", "1", "--no-progress"],
     {"missing": _missing, "file": _text, "empty folder": lambda d: _folder(d)}),
    ("eval --run", lambda p, d: ["eval", "--run", str(p), "--data", str(d)],
     {"missing": _missing, "file": _text, "empty folder": lambda d: _folder(d)}),
    ("replay", lambda p, d: ["replay", str(p), "--model", str(_garbage(d))], TAKE_INPUTS),
    ("replay --model", lambda p, d: ["replay", str(_good_take(d)), "--model", str(p)],
     MODEL_INPUTS),
    ("live --model", lambda p, d: ["live", "--backend", "sim", "--model", str(p),
                                   "--seconds", "1"], MODEL_INPUTS),
    ("live --sim-config", lambda p, d: ["live", "--backend", "sim", "--model",
                                        str(_garbage(d)), "--sim-config", str(p)],
     {"missing": _missing, "folder": _folder, "garbage": _garbage_toml}),
    ("record --sim-config", lambda p, d: ["record", "--backend", "sim", "--subject", "s",
                                          "--take", "t", "--out", str(d / "rec"),
                                          "--sim-config", str(p), "--seconds", "1"],
     {"missing": _missing, "folder": _folder, "garbage": _garbage_toml}),
    ("record --out", lambda p, d: ["record", "--backend", "sim", "--subject", "s", "--take",
                                   "t", "--out", str(p), "--seconds", "1"], {"file": _text}),
    ("enroll --sim-config", lambda p, d: ["enroll", "--backend", "sim", "--subject", "s",
                                          "--out", str(d / "rec"), "--sim-config", str(p)],
     {"missing": _missing, "folder": _folder, "garbage": _garbage_toml}),
    ("sim snapshot", lambda p, d: ["sim", "snapshot", "--sim-config", str(p), "--out",
                                   str(d / "snap")],
     {"missing": _missing, "folder": _folder, "garbage": _garbage_toml}),
    ("experiment --out", lambda p, d: ["experiment", "paper", "--quick", "--out", str(p)],
     {"file": _text}),
    ("demo --out", lambda p, d: ["demo", "--quick", "--no-preview", "--out", str(p)],
     {"file": _text}),
]  # fmt: skip

MATRIX = [
    pytest.param(build, make, id=f"{name}-{kind}")
    for name, build, inputs in CASES
    for kind, make in inputs.items()
]


def assert_one_line_error(code: int, err: str) -> str:
    assert code != 0, "a bad input must not exit 0"
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"want one line, got:\n{err}"
    assert ERROR_LINE.match(lines[0]), f"not 'avrig CMD: what. What next.': {lines[0]!r}"
    return lines[0]


@pytest.mark.parametrize(("build", "make"), MATRIX)
def test_bad_input_is_one_line_with_a_next_step(
    build: Callable[[Path, Path], list[str]],
    make: Callable[[Path], Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    bad = make(tmp_path)
    argv = build(bad, tmp_path)
    code = main(argv)
    line = assert_one_line_error(code, capsys.readouterr().err)
    assert line.startswith(f"avrig {argv[0]}: ")


@pytest.mark.parametrize(
    "argv", [["inspect", "x.mcap", "--jsno"], ["dataset", "build", "t.mcap", "--out", "d",
                                               "--bogus"], ["devices", "--nope"]]
)  # fmt: skip
def test_an_unknown_option_shows_the_subcommands_usage(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    prog = "avrig " + " ".join(a for a in argv[:2] if a in ("inspect", "dataset", "build",
                                                              "devices"))  # fmt: skip
    assert err.startswith(f"usage: {prog}"), err
    assert "unrecognized arguments: " + argv[-1] in err and "Traceback" not in err


def test_a_closed_pipe_ends_quietly(tmp_path: Path) -> None:
    """`avrig inspect TAKE | head`: the reader is gone before avrig writes (its end of the pipe
    is closed at once), so every write fails with EPIPE; avrig ends as Unix tools do."""
    take = _good_take(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(REPO), "DEPTHAI_TELEMETRY": "0"}
    p = subprocess.Popen(
        [sys.executable, "-m", "avrig", "inspect", str(take)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141  # 128 + SIGPIPE, as a shell reports `yes | head`
    assert "Traceback" not in err and "BrokenPipe" not in err, err


def test_errors_are_full_sentences_on_one_line() -> None:
    from capture.errors import ConfigError, one_line

    assert one_line("no take at x", "Give a take") == "no take at x. Give a take."
    assert one_line("two\nlines.", None) == "two lines."
    assert str(ConfigError("bad value", hint="Use 1.")) == "bad value. Use 1."
    assert one_line("Is it?", "Check `ls`") == "Is it? Check `ls`."


def test_the_top_level_usage_for_an_unknown_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["inspekt", "x.mcap"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: avrig ") and "invalid choice: 'inspekt'" in err


def test_enroll_refuses_zero_frames_a_hold_before_it_records(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["enroll", "--backend", "sim", "--subject", "s", "--out", str(tmp_path / "rec"),
            "--map-frames-per-hold", "0"]  # fmt: skip
    line = assert_one_line_error(main(argv), capsys.readouterr().err)
    assert "--map-frames-per-hold" in line and "at least 1" in line, line
    assert not (tmp_path / "rec").exists()  # nothing recorded, nothing to lose
