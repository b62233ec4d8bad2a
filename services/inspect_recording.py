"""``ibvs inspect REC.mcap``: what a recording holds; and the checked reader the tools share.

:func:`scan_records` walks an MCAP file record by record (``mcap.StreamReader``, chunk CRCs
checked) and tells three problems apart, each a :class:`RecordingError` (a UserError, one
line): not an MCAP file; incomplete (no footer: the writer was killed, ``ibvs recover``
salvages it); damaged (a chunk fails its CRC or does not decompress, or a record is
malformed). :func:`load_recording` reads a whole file into a :class:`Recording`: messages
(only the topics asked for, all of them counted), schemas, channels, the recorder's
``ibvs.recorder`` metadata and the attachments. A recording needs no schemas or metadata:
any MCAP file whose messages are msgpack payloads on ``ibvs/<cell>/...`` topics will do.

``ibvs inspect`` prints duration, topics with counts, rates and sequence gaps, the phases
(``servo/status`` modes), the training samples and result, the model and the config;
``--json`` gives the same as one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import struct
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from mcap.exceptions import EndOfFile
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from common.errors import UserError
from common.jacobian import JacobianModel
from common.messages import MessageError, ServoStatus, TrainResult, TrainSample
from common.recording_analysis import (
    Phase,
    cell_of,
    key_suffix,
    phases,
)
from services.recorder import METADATA_NAME, KeyStats, RecordedMessage, peek_stamp

RECOVER_HINT = "salvage what is readable with `ibvs recover {path} -o FIXED.mcap`"


class RecordingError(UserError):
    """A recording that cannot be read as it is; ``kind`` is ``not-mcap``, ``incomplete`` or
    ``damaged``, ``offset`` the byte where reading stopped."""

    def __init__(self, message: str, kind: str, offset: int) -> None:
        super().__init__(message)
        self.kind, self.offset = kind, offset


# ----------------------------------------------------------------------------- record level

@contextlib.contextmanager
def new_mcap(dest: Path, library: str) -> Iterator[Writer]:
    """A started MCAP writer on ``DEST.tmp``, finished and renamed to ``dest`` when the block
    ends without error, deleted when it fails: a tool never leaves a file written half."""
    tmp = dest.with_name(dest.name + ".tmp")
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(tmp, "wb") as out:
            writer = Writer(out, compression=CompressionType.ZSTD)
            writer.start(profile="", library=library)
            yield writer
            writer.finish()
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _chunk_records(chunk: Chunk) -> list[McapRecord]:
    """The records of one chunk, CRC checked; raises whatever a damaged chunk raises."""
    return breakup_chunk(chunk, validate_crc=True)


def _problem(path: Path, exc: BaseException, offset: int, started: bool) -> RecordingError:
    what = f"{type(exc).__name__}: {exc}".strip().rstrip(":")
    if not started:
        return RecordingError(f"{path} is not an MCAP file ({what}); give a recording made "
                                "by `ibvs record`", "not-mcap", offset)
    if isinstance(exc, EndOfFile | struct.error):
        return RecordingError(f"{path} is incomplete: it ends at byte {offset} without a "
                                "footer (was the recorder killed?); "
                                + RECOVER_HINT.format(path=path), "incomplete", offset)
    return RecordingError(f"{path} is damaged at byte {offset} ({what}); "
                            + RECOVER_HINT.format(path=path), "damaged", offset)


def scan_records(path: str | Path, on_bad_chunk: Callable[[int, Exception], None] | None = None
                 ) -> Iterator[tuple[int, McapRecord]]:
    """``(offset after the record, record)`` for every record, chunk contents unpacked.

    A damaged chunk raises :class:`RecordingError` unless ``on_bad_chunk(offset, exc)`` is
    given: then it is reported there and skipped (what ``ibvs recover`` does). Stops after
    the footer.
    """
    p = Path(path)
    try:
        stream: BinaryIO = open(p, "rb")  # noqa: SIM115 (closed below)
    except OSError as exc:
        raise UserError(f"cannot read {p}: {exc.strerror}") from None
    with stream:
        yield from _scan(p, stream, on_bad_chunk)


def _scan(p: Path, stream: BinaryIO, on_bad_chunk) -> Iterator[tuple[int, McapRecord]]:
    reader = StreamReader(stream, emit_chunks=True, record_size_limit=max(p.stat().st_size, 1))
    started = False
    try:
        for record in reader.records:
            started = True
            if not isinstance(record, Chunk):
                yield stream.tell(), record
                continue
            try:
                inner = _chunk_records(record)
            except Exception as exc:  # zstd, CRC, struct: a damaged chunk of any kind
                if on_bad_chunk is None:
                    raise
                on_bad_chunk(stream.tell(), exc)
                continue
            for r in inner:
                yield stream.tell(), r
    except Exception as exc:  # McapError, struct.error, zstd, ...: classified below
        raise _problem(p, exc, stream.tell(), started) from None


# ----------------------------------------------------------------------------- whole file

@dataclass
class TopicStats:
    """One topic: messages, first/last log time (ns), sequence bookkeeping (gaps)."""

    count: int = 0
    first_ns: int = 0
    last_ns: int = 0
    seq: KeyStats = field(default_factory=KeyStats)

    def add(self, log_time_ns: int, data: bytes) -> None:
        if not self.count:
            self.first_ns = log_time_ns
        self.count += 1
        self.last_ns = max(self.last_ns, log_time_ns)
        stamp = peek_stamp(data)
        self.seq.update(None if stamp is None else stamp[0])

    @property
    def rate_hz(self) -> float:
        span_s = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span_s if self.count > 1 and span_s > 0 else 0.0


@dataclass
class Recording:
    """A recording read by :func:`load_recording` (messages of the kept topics only)."""

    path: Path
    size_bytes: int
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[RecordedMessage] = field(default_factory=list)
    channel_of: list[int] = field(default_factory=list)
    """Channel id of each kept message (same index as ``messages``)."""
    topics: dict[str, TopicStats] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[Attachment] = field(default_factory=list)

    def of(self, suffix: str) -> list[RecordedMessage]:
        """Kept messages whose key suffix (after ``ibvs/<cell>/``) is ``suffix``."""
        return [m for m in self.messages if key_suffix(m.topic) == suffix]

    @property
    def cells(self) -> list[str]:
        return sorted({c for t in self.topics if (c := cell_of(t)) is not None})

    @property
    def span_ns(self) -> tuple[int, int]:
        stats = [s for s in self.topics.values() if s.count]
        if not stats:
            return 0, 0
        return min(s.first_ns for s in stats), max(s.last_ns for s in stats)


def _add(rec: Recording, record: McapRecord, keep: Callable[[str], bool]) -> None:
    if isinstance(record, Message):
        topic = rec.channels[record.channel_id].topic
        rec.topics.setdefault(topic, TopicStats()).add(record.log_time, record.data)
        if keep(topic):
            rec.messages.append(RecordedMessage(topic, record.log_time, record.publish_time,
                                                record.sequence, record.data))
            rec.channel_of.append(record.channel_id)
    elif isinstance(record, Channel):
        rec.channels[record.id] = record
    elif isinstance(record, Schema):
        rec.schemas[record.id] = record
    elif isinstance(record, Metadata):
        rec.metadata[record.name] = dict(record.metadata)
    elif isinstance(record, Attachment):
        rec.attachments.append(record)
    elif isinstance(record, Header):
        rec.header = record


def load_recording(path: str | Path, keep: Callable[[str], bool] = lambda _t: True
                   ) -> Recording:
    """Read a finished recording; raises :class:`RecordingError` (or UserError) when it is
    not MCAP, incomplete or damaged. ``keep(topic)`` chooses the messages held in memory."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such file")
    rec = Recording(path=p, size_bytes=p.stat().st_size)
    footer = False
    for _offset, record in scan_records(p):
        if isinstance(record, Message) and record.channel_id not in rec.channels:
            raise RecordingError(f"{p} is damaged: a message refers to channel "
                                   f"{record.channel_id}, never defined; "
                                   + RECOVER_HINT.format(path=p), "damaged", _offset)
        _add(rec, record, keep)
        footer = footer or isinstance(record, Footer)
    if not footer:  # pragma: no cover - StreamReader raises EndOfFile first
        raise _problem(p, EndOfFile(), rec.size_bytes, True)
    return rec


# ----------------------------------------------------------------------------- typed content

def decode_valid(messages: list[RecordedMessage], msg_type: type) -> list[Any]:
    """The payloads that decode as ``msg_type`` (the rest skipped: analysis, not training)."""
    out = []
    for m in messages:
        try:
            out.append(msg_type.decode(m.data))
        except MessageError:
            continue
    return out


def recorded_models(rec: Recording) -> list[tuple[str, JacobianModel]]:
    """Every model the recording carries, oldest first: ``train/result`` messages with
    ``model_json`` and ``.json`` attachments that are model files; ``(source, model)``."""
    out = []
    for i, res in enumerate(decode_valid(rec.of(TrainResult.KEY), TrainResult)):
        if res.model_json:
            model = parse_model(res.model_json)
            if model is not None:
                out.append((f"train/result #{i + 1}, {res.samples} samples", model))
    for att in rec.attachments:
        if att.name.endswith(".json"):
            model = parse_model(att.data.decode("utf-8", "replace"))
            if model is not None:
                out.append((f"attachment {att.name}", model))
    return out


def parse_model(text: str) -> JacobianModel | None:
    """The model in a model file's JSON text, or None if it is not one."""
    try:
        return JacobianModel.from_dict(json.loads(text))
    except (ValueError, UserError, TypeError):
        return None


def servo_phases(rec: Recording, merge: tuple[str, ...] = ()) -> list[Phase]:
    """Phases of the run from ``servo/status`` (recorded order)."""
    status = decode_valid(rec.of(ServoStatus.KEY), ServoStatus)
    return phases([(s.ipoc, s.mode, s.t_ns) for s in status], merge)


# ----------------------------------------------------------------------------- the summary

def summary(rec: Recording) -> dict[str, Any]:
    """Everything ``ibvs inspect`` shows, as plain data."""
    t0, t1 = rec.span_ns
    meta = rec.metadata.get(METADATA_NAME, {})
    samples = decode_valid(rec.of(TrainSample.KEY), TrainSample)
    results = decode_valid(rec.of(TrainResult.KEY), TrainResult)
    return {
        "path": str(rec.path), "size_bytes": rec.size_bytes,
        "library": rec.header.library if rec.header else "",
        "start_ns": t0, "end_ns": t1, "duration_s": (t1 - t0) / 1e9, "cells": rec.cells,
        "topics": {t: {"count": s.count, "rate_hz": round(s.rate_hz, 3), "gaps": s.seq.gaps,
                       "restarts": s.seq.restarts, "undecodable": s.seq.undecodable}
                   for t, s in sorted(rec.topics.items())},
        "recorder": {k: _maybe_json(v) for k, v in meta.items()},
        "phases": [{"mode": p.mode, "first_ipoc": p.first_ipoc, "last_ipoc": p.last_ipoc,
                    "cycles": p.cycles, "duration_s": round(p.duration_s, 3)}
                   for p in servo_phases(rec)],
        "training": {"samples": len(samples),
                     "per_dof": {d: sum(s.dof == d for s in samples) for d in "xyzabc"},
                     "results": [{"ok": r.ok, "task": r.task, "message": r.message,
                                  "samples": r.samples} for r in results]},
        "models": [_model_summary(src, m) for src, m in recorded_models(rec)],
        "attachments": [{"name": a.name, "media_type": a.media_type, "bytes": len(a.data),
                         "text": _text_or_none(a)} for a in rec.attachments],
    }


def _maybe_json(v: str) -> Any:
    try:
        return json.loads(v)
    except ValueError:
        return v


def _text_or_none(a: Attachment) -> str | None:
    if a.media_type.startswith("application/octet") or len(a.data) > 200_000:
        return None
    return a.data.decode("utf-8", "replace")


def _model_summary(source: str, m: JacobianModel) -> dict[str, Any]:
    return {"source": source, "task": m.task, "created": m.created, "method": m.method,
            "degree": m.degree, "sigma_source": m.sigma_source,
            "condition_number": _finite_or_none(m.condition_number), "usable": not m.problems(),
            "accepted": int(m.accepted.sum()), "f_d_px": [round(float(v), 3) for v in m.f_d]}


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _number(x: float | None) -> str:
    """A finite value in full with one decimal (1383.4, 123456.7; never 1.383e+03), else inf."""
    return "inf" if x is None else f"{x:.1f}"


def _time(ns: int) -> str:
    from datetime import UTC, datetime

    return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="milliseconds")


def format_summary(s: dict[str, Any], show_config: bool = False) -> str:
    """The text ``ibvs inspect`` prints."""
    lines = [f"{s['path']}: {s['size_bytes'] / 2**20:.2f} MiB, written by "
             f"{s['library'] or 'unknown'}; cells {', '.join(s['cells']) or 'none'}",
             f"time: {_time(s['start_ns'])} .. {_time(s['end_ns'])} "
             f"({s['duration_s']:.2f} s)", "topics: messages, rate, sequence gaps:"]
    width = max((len(t) for t in s["topics"]), default=10)
    for topic, t in s["topics"].items():
        extra = "".join(f", {t[k]} {k}" for k in ("restarts", "undecodable") if t[k])
        lines.append(f"  {topic:<{width}} {t['count']:>8} {t['rate_hz']:>9.2f} Hz "
                     f"{t['gaps']:>5} missing{extra}")
    lines += _format_phases(s["phases"]) + _format_training(s["training"])
    lines += [f"model ({m['source']}): task {m['task']!r}, method {m['method']}, degree "
              f"{m['degree']}, condition number {_number(m['condition_number'])}, "
              f"{m['accepted']}/48 accepted, {'usable' if m['usable'] else 'NOT usable'}"
              for m in s["models"]] or ["model: none recorded"]
    for a in s["attachments"]:
        lines.append(f"attachment {a['name']} ({a['media_type']}, {a['bytes']} bytes)")
        if show_config and a["name"].endswith(".toml") and a["text"]:
            lines += ["  " + line for line in a["text"].splitlines()]
    if not s["recorder"]:
        lines.append("no ibvs.recorder metadata (not written by `ibvs record`, or unfinished)")
    return "\n".join(lines)


def _format_phases(ph: list[dict[str, Any]]) -> list[str]:
    if not ph:
        return ["phases: no servo/status recorded"]
    shown = ph if len(ph) <= 20 else [*ph[:10], None, *ph[-9:]]
    out = [f"phases ({len(ph)}, from servo/status):"]
    for p in shown:
        out.append("  ..." if p is None else
                   f"  {p['mode']:<8} ipoc {p['first_ipoc']}..{p['last_ipoc']} "
                   f"({p['cycles']} cycles, {p['duration_s']:.2f} s)")
    return out


def _format_training(t: dict[str, Any]) -> list[str]:
    per = ", ".join(f"{d} {n}" for d, n in t["per_dof"].items())
    out = [f"training: {t['samples']} train/sample messages ({per})"]
    for r in t["results"]:
        out.append(f"  result: {'ok' if r['ok'] else 'FAILED'}, task {r['task']!r}, "
                   f"{r['samples']} samples: {r['message'][:160]}")
    return out


# ----------------------------------------------------------------------------- the command

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="REC.mcap", help="the recording to inspect")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead")
    parser.add_argument("--config", action="store_true",
                        help="also print the attached cell config")


def run(args: argparse.Namespace) -> int:
    rec = load_recording(args.recording)
    s = summary(rec)
    if args.json:
        json.dump(s, sys.stdout, indent=2, default=_json_default)
        print()
    else:
        print(format_summary(s, args.config))
    return 0


def _json_default(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.hex()
    return float(v) if hasattr(v, "__float__") else str(v)

