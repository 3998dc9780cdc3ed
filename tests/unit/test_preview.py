"""Preview server: the page shows the published values and they change (headless Chromium),
publishing never blocks, the mesh blob decodes from its documented layout, a busy port is
our error."""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from inference.outputs import LiveFrame, OutputError
from inference.preview import PreviewMesh, PreviewServer, pack_mesh

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def jaw(seq: int) -> float:
    return round(0.5 + 0.45 * np.sin(seq / 7.0), 4)


def frame(seq: int) -> LiveFrame:
    w = np.zeros(52)
    w[17] = jaw(seq)
    w[0] = (seq % 50) / 50
    return LiveFrame(
        time.monotonic_ns(), seq, w, [0.0, 0.2, 0.0, 0.0, 0.0, 600.0], face_box=(100, 50, 300, 250),
        added_latency_ns=3_000_000 + 10_000 * (seq % 10), end_to_end_latency_ns=40_000_000,
    )  # fmt: skip


def small_mesh() -> PreviewMesh:
    """A stand-in mesh: a 3x3 vertex grid facing the camera, two shapes that move it."""
    xs, ys = np.meshgrid([-50.0, 0.0, 50.0], [-50.0, 0.0, 50.0])
    v = np.stack([xs.ravel(), ys.ravel(), np.full(9, -80.0)], axis=1).astype(np.float32)
    f = np.array(
        [[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4], [3, 4, 7], [3, 7, 6], [4, 5, 8], [4, 8, 7]]
    )
    d = np.zeros((52, 9, 3), np.float32)
    d[17, 6:9, 1] = 30.0  # jawOpen pulls the bottom row down
    d[0, 0, 2] = -5.0
    return PreviewMesh(v, f.astype(np.uint32), d)


def test_busy_port_is_our_error_with_a_hint() -> None:
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen()
    try:
        with pytest.raises(OutputError, match="in use") as err:
            PreviewServer(port=blocker.getsockname()[1])
        assert "--preview PORT" in (err.value.hint or "")
    finally:
        blocker.close()


def test_mesh_blob_decodes_from_its_documented_layout() -> None:
    mesh = small_mesh()
    header, blob = pack_mesh(mesh)
    n_v, n_f = header["vertices"], header["faces"]
    off = 0
    neutral = np.frombuffer(blob, "<f4", n_v * 3, off).reshape(n_v, 3)
    off += n_v * 12
    faces = np.frombuffer(blob, "<u4", n_f * 3, off).reshape(n_f, 3)
    off += n_f * 12
    dense = np.zeros((52, n_v, 3), np.float32)
    for i, n in enumerate(header["shape_counts"]):
        idx = np.frombuffer(blob, "<u4", n, off)
        off += 4 * n
        dense[i, idx] = np.frombuffer(blob, "<f4", 3 * n, off).reshape(n, 3)
        off += 12 * n
    assert off == len(blob)
    np.testing.assert_array_equal(neutral, mesh.neutral_mm)
    np.testing.assert_array_equal(faces, mesh.faces)
    np.testing.assert_array_equal(dense, mesh.deltas_mm)
    assert header["shape_counts"][17] == 3 and sum(header["shape_counts"]) == 4, "sparse"


def test_publish_never_blocks_and_slow_clients_drop_states() -> None:
    bgr = np.zeros((400, 640, 3), np.uint8)
    with PreviewServer(port=0, mesh=small_mesh(), state_fps=10) as srv:
        # a client that connects to the stream and never reads
        stalled = socket.create_connection(srv._httpd.server_address[:2])
        stalled.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
        # and one that reads a few messages
        got: list[dict] = []

        def read() -> None:
            with urllib.request.urlopen(srv.url + "events", timeout=5) as r:
                for line in r:
                    if line.startswith(b"data: "):
                        got.append(json.loads(line[6:]))
                        if len(got) >= 5:
                            return

        reader = threading.Thread(target=read)
        reader.start()
        worst = 0.0
        for k in range(400):
            t = time.perf_counter()
            srv.publish(frame(k), bgr=bgr, audio_level_db=-20.0, stats={"drops": 0})
            worst = max(worst, time.perf_counter() - t)
            time.sleep(0.002)
        reader.join(timeout=10)
        state = json.loads(urllib.request.urlopen(srv.url + "state.json", timeout=5).read())
        stalled.close()
        assert srv.stats.published == 400
        assert srv.stats.dropped > 0, "a client at 10 states/s misses most of ~400/s"
    assert worst < 0.05, f"publish took {worst * 1e3:.1f} ms"
    seqs = [m["state"]["seq"] for m in got]
    assert len(seqs) == 5 and seqs == sorted(seqs) and len(set(seqs)) == 5
    assert any("jpeg" in m for m in got)
    assert state["seq"] == 399 and state["blendshapes"][17] == pytest.approx(jaw(399), abs=1e-4)
    assert state["latency_ms"]["added"]["p50"] == pytest.approx(3.05, abs=0.06)
    assert state["latency_ms"]["end_to_end"]["p99"] == pytest.approx(40.0, abs=1e-6)


def dump_dom(url: str, tmp: Path) -> str:
    args = [
        CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
        "--no-first-run", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", f"--user-data-dir={tmp}", "--virtual-time-budget=2000", "--dump-dom", url,
    ]  # fmt: skip
    return subprocess.run(args, capture_output=True, text=True, timeout=60, check=True).stdout


@pytest.mark.skipif(CHROMIUM is None, reason="needs a headless Chromium (Debian's chromium)")
def test_page_shows_the_published_values_and_they_change(tmp_path: Path) -> None:
    stop = threading.Event()
    with PreviewServer(port=0, mesh=small_mesh()) as srv:

        def publish() -> None:
            k = 0
            while not stop.is_set():
                srv.publish(
                    frame(k), bgr=np.full((200, 320, 3), k % 255, np.uint8), audio_level_db=-12.0
                )
                k += 1
                time.sleep(1 / 60)

        pub = threading.Thread(target=publish)
        pub.start()
        try:
            doms = []
            for i in range(2):
                doms.append(dump_dom(srv.url + "?burst=4", tmp_path / f"profile{i}"))
                time.sleep(0.3)
        finally:
            stop.set()
            pub.join()
    seen = []
    for dom in doms:
        seq = int(re.search(r'id="seq">(\d+)<', dom).group(1))
        value = float(re.search(r'id="bs-jawOpen"[^>]*data-value="([^"]+)"', dom).group(1))
        assert value == pytest.approx(jaw(seq), abs=1e-3), "the bar shows that frame's jawOpen"
        assert len(re.findall(r'class="bs( speech)?" id="bs-', dom)) == 52, "52 named bars"
        assert "9 vertices, 8 triangles" in dom, "the stand-in mesh reached the avatar"
        assert re.search(r'id="audio-db">-12.0<', dom)
        seen.append((seq, value))
    assert seen[1][0] > seen[0][0], "later snapshot, later frame"
    assert seen[1][1] != seen[0][1], "and the values changed"
