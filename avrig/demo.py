"""``avrig demo``'s wiring: record -> label -> dataset -> train -> replay live, on the simulator.

Everything the rig does, end to end, with no hardware and no network:

1. record takes of simulated subjects (the same Recorder as ``avrig record --backend sim``,
   virtual pacing: as fast as the renderer goes), the sim's ground truth beside each;
2. label them (see :data:`LABEL_NOTE`: the sim's ground truth stands in for the labeller);
3. build the training shards (``avrig dataset build``'s entry function);
4. train a small causal model with modality dropout and export it to ONNX (``avrig train``'s
   entry functions); reused when the same settings trained it before;
5. replay the held-out subject's take through the live path (``avrig replay``'s path: the
   synchroniser, face tracker, streaming log-mel, ONNX Runtime, smoothing) at real time,
   to the preview page and a Live Link Face CSV.

Everything is kept under ``out_dir`` (``~/.cache/avrig/demo`` by default): a second run reuses
the takes, the dataset and the model, and only replays.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from capture.errors import ConfigError

LABEL_NOTE = (
    "note: the demo labels the takes from the simulator's ground truth (the blendshapes it "
    "rendered), not with the ICP + blendshape labeller (`avrig label`), which is not wired "
    "into the demo yet"
)


@dataclass(frozen=True)
class DemoConfig:
    """How big the demo is.

    Attributes:
        out_dir: takes, dataset, run, model, CSV.
        train_seconds: length of each training take (two per training subject).
        held_out_seconds: length of the held-out take replayed at the end.
        n_train_subjects: simulated training subjects (one held out besides).
        steps, batch_size: training.
        width, height, rgb_fps: the simulated camera (30 fps halves the rendering cost).
        preview_port: the preview page's port (0: any free one); None: no preview.
        replay_speed: 1.0 replays in real time.
        threads: torch / ONNX Runtime threads.
        progress: progress bars.

    Raises:
        ConfigError: sizes out of range.
    """

    out_dir: Path = field(default_factory=lambda: Path.home() / ".cache" / "avrig" / "demo")
    train_seconds: float = 12.0
    held_out_seconds: float = 10.0
    n_train_subjects: int = 2
    steps: int = 400
    batch_size: int = 32
    width: int = 640
    height: int = 400
    rgb_fps: float = 30.0
    preview_port: int | None = 8080
    replay_speed: float = 1.0
    threads: int = 2
    progress: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "out_dir", Path(self.out_dir).expanduser())
        if not (2.0 <= self.train_seconds <= 600 and 2.0 <= self.held_out_seconds <= 600):
            raise ConfigError("take lengths must be within 2..600 s", hint="Use the defaults.")
        if not 1 <= self.n_train_subjects <= 6:
            raise ConfigError("n_train_subjects must be 1..6", hint="Use 2.")
        if self.steps < 1 or self.batch_size < 1 or self.threads < 1:
            raise ConfigError("steps, batch_size and threads must be >= 1", hint="Use 600/32/2.")
        if not self.replay_speed > 0:
            raise ConfigError("replay_speed must be > 0", hint="Use 1.0 (real time).")

    def model_key(self) -> dict[str, Any]:
        """What the trained model depends on (a change retrains)."""
        d = asdict(self)
        for k in ("out_dir", "preview_port", "replay_speed", "progress", "threads"):
            d.pop(k)
        return d


# Identities the Haar detector finds (docs: a known bias of that detector).
_SUBJECT_SEEDS = (7, 2, 3, 4, 5, 6, 8)
_VOICES = ("kal", "slt")


def _say(step: str, msg: str) -> None:
    print(f"[demo {step}] {msg}", flush=True)


def _sim_toml(seed: int, subject_seed: int, seconds: float, voice: str, cfg: DemoConfig) -> str:
    depth_fps = cfg.rgb_fps / 2
    return (
        f'seed = {seed}\npacing = "virtual"\nduration_s = {seconds}\nkind = "speech"\n\n'
        f'[subject]\nseed = {subject_seed}\n\n[speech]\nvoice = "{voice}"\n\n'
        f"[camera]\nwidth = {cfg.width}\nheight = {cfg.height}\nrgb_fps = {cfg.rgb_fps}\n"
        f"depth_fps = {depth_fps}\n"
    )


def _record(cfg: DemoConfig) -> tuple[list[Path], Path]:
    """Record what is missing; returns (training takes, the held-out take)."""
    from avrig.commands.experiment import record_sim_take

    takes_dir = cfg.out_dir / "takes"
    conf_dir = cfg.out_dir / "sim_configs"
    cache = cfg.out_dir / "cache"
    conf_dir.mkdir(parents=True, exist_ok=True)
    plan: list[tuple[str, str, int, int, float, str]] = []
    for i in range(cfg.n_train_subjects):
        for j in range(2):
            plan.append((f"sim{i:02d}", f"take{j}", 100 + 10 * i + j, _SUBJECT_SEEDS[i],
                         cfg.train_seconds, _VOICES[i % 2]))  # fmt: skip
    held = f"sim{cfg.n_train_subjects:02d}"
    plan.append((held, "take0", 999, _SUBJECT_SEEDS[cfg.n_train_subjects], cfg.held_out_seconds,
                 _VOICES[cfg.n_train_subjects % 2]))  # fmt: skip
    paths = []
    for n, (subject, take, seed, subject_seed, seconds, voice) in enumerate(plan, 1):
        path = takes_dir / subject / f"{take}.mcap"
        truth = path.with_name(f"{take}.truth.npz")
        if path.is_file() and truth.is_file():
            _say("1/5 record", f"take {n}/{len(plan)} {subject}/{take}: recorded before, kept")
        else:
            conf = conf_dir / f"{subject}_{take}.toml"
            conf.write_text(_sim_toml(seed, subject_seed, seconds, voice, cfg))
            _say("1/5 record", f"take {n}/{len(plan)} {subject}/{take}: {seconds:.0f} s of a "
                 f"simulated subject talking ({voice} voice), rendering...")  # fmt: skip
            t0 = time.perf_counter()
            spec = _Spec(subject, take, seconds)
            path = record_sim_take(spec, conf, takes_dir, cache)
            _say("1/5 record", f"  -> {path} in {time.perf_counter() - t0:.0f} s")
        paths.append(path)
    return paths[:-1], paths[-1]


@dataclass(frozen=True)
class _Spec:
    """What ``record_sim_take`` reads of a take spec."""

    subject: str
    take: str
    seconds: float


def _dataset(cfg: DemoConfig, takes: list[Path], held_out: Path) -> Path:
    from inference.dataset import DatasetConfig, build_dataset

    data = cfg.out_dir / "dataset"
    if (data / "index.json").is_file() and (data / "demo.json").is_file():
        if json.loads((data / "demo.json").read_text()) == cfg.model_key():
            _say("3/5 dataset", f"{data}: built before, kept")
            return data
    if data.exists():
        shutil.rmtree(data)
    _say("3/5 dataset", "face crops (the live tracker), log-mel windows and targets per frame")
    s = build_dataset(
        DatasetConfig(
            takes=(*takes, held_out),
            out_dir=data,
            context="causal",
            targets="truth",
            holdout=(held_out.parent.name,),
            progress=cfg.progress,
        )
    )
    for t in s.takes:
        _say("3/5 dataset", f"  {t.take}: {t.kept}/{t.rgb_frames} frames, face found "
             f"{100 * t.face_found_frac:.0f}%")  # fmt: skip
    (data / "demo.json").write_text(json.dumps(cfg.model_key()))
    return data


def _train(cfg: DemoConfig, data: Path, held_subject: str) -> Path:
    from inference.export import export_checkpoint
    from inference.train import TrainConfig, train

    run = cfg.out_dir / "run"
    model = cfg.out_dir / "model.onnx"
    key_file = cfg.out_dir / "model.json"
    if model.is_file() and key_file.is_file():
        if json.loads(key_file.read_text()) == cfg.model_key():
            _say("4/5 train", f"{model}: trained before with these settings, reused")
            return model
    if run.exists():
        shutil.rmtree(run)
    _say("4/5 train", f"causal audiovisual network, modality dropout (audio 0.25, video 0.25), "
         f"{cfg.steps} steps of {cfg.batch_size} clips")  # fmt: skip
    result = train(
        TrainConfig(
            data_dir=data,
            out_dir=run,
            audio_drop=0.25,
            video_drop=0.25,
            context="causal",
            steps=cfg.steps,
            batch_size=cfg.batch_size,
            num_threads=cfg.threads,
            checkpoint_every=cfg.steps,
            held_out_subjects=(held_subject,),
            progress=cfg.progress,
        )
    )
    assert result.checkpoint is not None
    export_checkpoint(result.checkpoint, model)
    key_file.write_text(json.dumps(cfg.model_key()))
    _say("4/5 train", f"  loss {result.final_loss:.4g}; exported {model}")
    return model


@dataclass(frozen=True)
class DemoResult:
    """Where the demo left its results."""

    out_dir: Path
    model: Path
    held_out_take: Path
    csv: Path
    preview_url: str | None
    stats: Any


def run_demo(cfg: DemoConfig) -> DemoResult:
    """Run the whole demo; see the module docstring.

    Raises:
        ConfigError, ModelError, OutputError (preview port in use), DatasetError.
    """
    from inference.live import LiveConfig, run_live
    from inference.outputs import CsvConfig, CsvWriter
    from sync.replay import SessionReplay

    t0 = time.perf_counter()
    _say("start", f"everything goes to {cfg.out_dir} (a second run reuses it)")
    takes, held_out = _record(cfg)
    _say("2/5 label", LABEL_NOTE)
    data = _dataset(cfg, takes, held_out)
    model = _train(cfg, data, held_out.parent.name)

    csv = cfg.out_dir / "demo_live.csv"
    cfg_live = LiveConfig(model_path=model, threads=1, read_timeout_s=5.0)
    fps = round(cfg.rgb_fps)
    preview_url = None
    _say("5/5 live", f"replaying the held-out subject's take {held_out} through the live path "
         f"at {cfg.replay_speed}x")  # fmt: skip
    with CsvWriter(CsvConfig(csv, fps=fps)) as writer:
        preview_cm: Any = None
        if cfg.preview_port is not None:
            from avrig.commands.live import preview_mesh
            from inference.preview import PreviewServer

            preview_cm = PreviewServer("127.0.0.1", cfg.preview_port, mesh=preview_mesh())
            preview_url = preview_cm.url
            _say("5/5 live", f"open the preview page: {preview_url}")
        try:
            with SessionReplay(held_out, speed=cfg.replay_speed) as replay:
                stats = run_live(
                    cfg_live,
                    replay.camera,
                    replay.microphone,
                    [writer],
                    preview=preview_cm,
                    status=lambda line: _say("5/5 live", line),
                )
        finally:
            if preview_cm is not None:
                preview_cm.close()
    for line in stats.summary_lines():
        _say("5/5 live", line)
    _say("done", f"in {time.perf_counter() - t0:.0f} s. Where to look:")
    print(f"  takes:          {cfg.out_dir / 'takes'} (open a .mcap in Foxglove)")
    print(f"  dataset:        {data}")
    print(f"  training run:   {cfg.out_dir / 'run'} (losses.png)")
    print(f"  model:          {model}")
    print(f"  live CSV:       {csv} (Live Link Face layout)")
    if preview_url:
        print(f"  preview page:   {preview_url} (served while the replay ran; run "
              f"`avrig replay {held_out} --model {model} --preview 8080` to see it again)")  # fmt: skip
    sys.stdout.flush()
    return DemoResult(cfg.out_dir, model, held_out, csv, preview_url, stats)
