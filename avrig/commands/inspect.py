"""Show what a take holds: streams, durations, rates, gaps, drops, clock models and how much
of the take's time span each stream covers. ``--json`` prints the same as data.

A take that lost its end (the recording was killed, the power or the disk failed) is read up
to its last complete chunk and marked TRUNCATED; `avrig recover TAKE` rewrites it as a
proper file.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("take", type=Path, help="the take's .mcap file")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def _fmt_dropped(d: Any) -> str:
    if not isinstance(d, dict) or not d:
        return "0"
    return (
        f"{sum(int(v) for v in d.values())} (" + ", ".join(f"{k} {v}" for k, v in d.items()) + ")"
    )


def format_report(r: dict[str, Any]) -> str:
    """The report as the table ``avrig inspect`` prints."""
    s = r["session"]
    state = "complete" if r["complete"] else "TRUNCATED: run `avrig recover " + r["path"] + "`"
    lines = [
        f"{r['path']}  {r['file_bytes'] / 2**20:.1f} MiB  {r['chunks']} chunks  {state}",
        f"subject {s.get('subject', '?')}  take {s.get('take', '?')}  backend "
        f"{s.get('backend', '?')}  avrig {s.get('software_version', '?')}  started "
        f"{s.get('started_utc', '?')}",
        f"span {r['span']['seconds']:.2f} s of host time",
        "",
        f"  {'stream':<13}{'msgs':>8}{'duration':>11}{'rate':>12}{'seq gaps':>10}"
        f"{'max step':>11}{'coverage':>10}",
    ]
    for topic, e in r["streams"].items():
        cov = e.get("coverage")
        lines.append(
            f"  {topic:<13}{e['count']:>8}{e['duration_s']:>9.2f} s{e['rate_hz']:>9.2f} Hz"
            f"{e['seq_gaps']:>10}{e['max_step_ms']:>8.1f} ms"
            + (f"{100 * cov:>9.1f}%" if cov is not None else f"{'-':>10}")
        )
        if "samples" in e:
            lines.append(
                f"  {'':<13}{e['samples']} samples at {e['sample_rate_hz']:.2f} Hz host time, "
                f"{e['sample_gaps']} samples missing, {e['overflows']} overflows"
            )
    if r["loss"]:
        lines += ["", "  loss (avrig.loss)"]
        for name, e in r["loss"].items():
            if not isinstance(e, dict):
                lines.append(f"    {name:<7}{e}")
                continue
            lines.append(
                f"    {name:<7}received {e.get('received', '?')}  written {e.get('written', '?')}"
                f"  dropped {_fmt_dropped(e.get('dropped'))}  seq gaps {e.get('seq_gaps', 0)}"
                f" ({e.get('seq_missing', 0)} missing)"
                + (
                    f"  overflows {e.get('audio_overflows', 0)}"
                    f"  samples missing {e.get('audio_missing_samples', 0)}"
                    if name == "audio"
                    else ""
                )
            )
    else:
        lines += ["", "  loss: no avrig.loss record (the recording did not finish)"]
    if r["clocks"]:
        lines += ["", "  clocks (avrig.clocks)"]
        for name, c in r["clocks"].items():
            if not isinstance(c, dict):
                lines.append(f"    {name:<7}{c}")
                continue
            drift = c.get("drift_ppm", float("nan"))
            rate = ""
            if c.get("unit") == "sample" and c.get("ns_per_tick"):
                rate = f"  rate {1e9 / float(c['ns_per_tick']):.3f} Hz"
            lines.append(
                f"    {name:<7}{c.get('clock_id', '?')}  drift {drift:+.2f} ppm{rate}  offset from "
                f"{c.get('source', '?')}  jitter {float(c.get('host_jitter_ns', 0)) / 1e6:.2f} ms"
                f"  latency p50 {float(c.get('latency_p50_ns', 0)) / 1e6:.1f} ms"
                f"  epoch {c.get('epoch', 0)}  {c.get('n_points', 0)} points"
            )
    else:
        lines += ["", "  clocks: no avrig.clocks record"]
    lines += _segment_lines(r)
    return "\n".join(lines)


def _segment_lines(r: dict[str, Any]) -> list[str]:
    """A device that went away and came back: its sessions (each with its own clock
    model) and the gaps between them, with their reasons."""
    segs, gaps = r.get("segments") or {}, r.get("gaps") or []
    if not gaps and all(len(v) <= 1 for v in segs.values()):
        return []
    t0 = r["span"]["first_ns"]
    lines = ["", "  clock segments (avrig.segments: one per device session)"]
    for name, entries in segs.items():
        for e in entries:
            lines.append(
                f"    {name:<7}#{e['index']}  {e['began']:<13}from +{(e['first_ns'] - t0) / 1e9:.2f} s"
                f"  {e['seconds']:.2f} s  {e['messages']} msgs  drift {e['drift_ppm']:+.2f} ppm"
            )
    lines += ["", "  gaps (nothing recorded from the stream)"]
    for g in gaps:
        lines.append(
            f"    {g['stream']:<7}{g['reason']:<13}{g['duration_ns'] / 1e9:.2f} s"
            f" from +{(g['t_from_ns'] - t0) / 1e9:.2f} s"
        )
    return lines


def _json_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_json_safe(x) for x in v]
    return v


def run(args: argparse.Namespace) -> int:
    from avrig.commands.checks import take_file
    from sync.export import inspect_take

    report = inspect_take(take_file(args.take))
    labels = labels_summary(args.take)
    if labels is not None:
        report["labels"] = labels
        # the take's A/V offset (measured when it was labelled), at the top: what a studio
        # script checks
        report["av_offset"] = labels["av_offset"]
    if args.json:
        print(json.dumps(_json_safe(report), indent=2, sort_keys=True))
    else:
        print(format_report(report))
        if labels is not None:
            print(format_labels(labels))
    return 0


def labels_summary(take: Any) -> dict[str, Any] | None:
    """The labels file beside the take (``avrig label``), summarised; ``None`` if absent."""
    from pathlib import Path

    from fitting.labels import labels_path, read_labels

    p = labels_path(Path(take))
    if not p.exists():
        return None
    lab = read_labels(p)
    av = json.loads(lab.metadata["av_offset"]) if "av_offset" in lab.metadata else None
    # per camera session (a device reset starts a new clock segment): a segment with few
    # trusted labels is where the labeller lost the face after the reconnect
    segments = {
        str(int(k)): {
            "frames": int((lab.rgb_segment == k).sum()),
            "trusted": int(lab.trusted[lab.rgb_segment == k].sum()),
        }
        for k in sorted(set(lab.rgb_segment.tolist()))
    }
    return {
        "path": str(p),
        "frames": len(lab),
        "trusted": int(lab.trusted.sum()),
        "segments": segments,
        "landmark_source": lab.metadata.get("landmark_source", ""),
        "rig": lab.metadata.get("rig", ""),
        "av_offset": av,
    }


def format_labels(s: dict[str, Any]) -> str:
    """The labels section of ``avrig inspect``: counts, and the A/V offset (from bilabial
    releases: reading, uncertainty, pairs) with a warning beyond the production budget (audio
    5 ms early .. 15 ms late, EBU R37). ``--json`` gives ``labels.av_offset`` in full:
    ``audio_late_ms``, ``uncertainty_ms``, ``n_pairs``, ``pairs``, ``method``, ..."""
    lines = [
        f"labels: {s['path']}",
        f"  {s['frames']} frames, {s['trusted']} trusted; rig {s['rig']}, "
        f"landmarks {s['landmark_source']}",
    ]
    segments = s.get("segments", {})
    if len(segments) > 1:  # only a take with a camera reset has more than one
        lines.append(
            "  per camera session: "
            + ", ".join(
                f"{k}: {v['trusted']} of {v['frames']} trusted" for k, v in segments.items()
            )
        )
    av = s.get("av_offset")
    if av:
        from fitting.av_offset import AvOffset

        try:
            off = AvOffset.from_dict(av)
        except ValueError as e:
            lines.append(f"  A/V offset: {e}")
        else:
            lines.append(f"  {off.summary()}")
            warn = off.warning()
            if warn:
                lines.append(f"  WARNING: {warn}")
    return "\n".join(lines)
