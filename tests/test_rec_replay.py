"""`ibvs replay` into a real `ibvs record` process: the replayed payloads are the recorded ones,
byte for byte, per topic and in order."""

from __future__ import annotations

import signal
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from services.recorder import read_recording
from tests.test_recorder import free_endpoint, start_recorder, stop

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sample-training.mcap"


def _by_topic(path: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = defaultdict(list)
    for m in read_recording(path):
        suffix = m.topic.split("/", 2)[2]
        out[suffix].append(m.data)
    return dict(out)


def _replay(rec: Path, cell: str, ep: str, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "services.cli", "replay", str(rec), "--cell", cell,
           "--connect", ep, "--wait-for", "recorder", "--wait-s", "15", "--log-level",
           "warning", *extra]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_replay_is_byte_identical_per_topic(tmp_path):
    ep, out = free_endpoint(), tmp_path / "replayed.mcap"
    rec = start_recorder("rp1", ep, "-o", str(out))
    try:
        done = _replay(SAMPLE, "rp1", ep, "--speed", "0")
    finally:
        code, text = stop(rec, signal.SIGINT)
    assert done.returncode == 0, done.stderr
    assert code == 0, text
    original, replayed = _by_topic(SAMPLE), _by_topic(out)
    assert set(replayed) == set(original)
    for topic, payloads in original.items():
        assert replayed[topic] == payloads, f"{topic}: replayed payloads differ"
    assert "sequence gaps 0" in text  # the original seqs, none lost on the way


def test_replay_keeps_the_timing_and_filters_topics(tmp_path):
    ep, out = free_endpoint(), tmp_path / "replayed.mcap"
    rec = start_recorder("rp2", ep, "-o", str(out))
    try:
        done = _replay(SAMPLE, "rp2", ep, "--speed", "20", "--topics", "train/*")
    finally:
        stop(rec, signal.SIGINT)
    assert done.returncode == 0, done.stderr
    original = [m for m in read_recording(SAMPLE) if "/train/" in m.topic]
    replayed = read_recording(out)
    assert {m.topic.split("/", 2)[2] for m in replayed} == {"train/sample", "train/progress",
                                                            "train/result"}
    assert [m.data for m in replayed] == [m.data for m in original]
    span_orig = (original[-1].log_time - original[0].log_time) / 1e9
    span_replay = (replayed[-1].log_time - replayed[0].log_time) / 1e9
    assert span_replay == pytest.approx(span_orig / 20, rel=0.3, abs=0.15)
