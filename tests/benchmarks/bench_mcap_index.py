"""How the MCAP writer's memory grows with a recording's length (why the host files rotate).

The writer keeps one chunk index entry per flushed chunk until the file is closed, for the
summary. The recorder flushes once a second (a killed recorder loses at most that), so the
entries grow with the file. This writes ``--minutes`` of a recorder-like stream (600 messages
a second on 20 channels, 120 B each, one flush a second) into memory and prints the memory
the writer holds (``tracemalloc``), per simulated minute.

    python tests/benchmarks/bench_mcap_index.py --minutes 10
"""

from __future__ import annotations

import argparse
import io
import tracemalloc

from mcap.writer import CompressionType, Writer

MESSAGES_PER_S = 600
CHANNELS = 20


def traced_mib_per_minute(minutes: int) -> list[float]:
    """Memory traced (MiB) after each simulated minute of writing."""
    tracemalloc.start()
    writer = Writer(io.BytesIO(), compression=CompressionType.ZSTD)
    writer.start(profile="", library="bench")
    schema = writer.register_schema(name="s", encoding="jsonschema", data=b"{}")
    channels = [writer.register_channel(topic=f"t{i}", message_encoding="msgpack",
                                        schema_id=schema) for i in range(CHANNELS)]
    base = tracemalloc.get_traced_memory()[0]
    out, seq = [], 0
    for second in range(1, 60 * minutes + 1):
        for k in range(MESSAGES_PER_S):
            writer.add_message(channel_id=channels[k % CHANNELS], log_time=seq,
                               publish_time=seq, data=b"x" * 120, sequence=seq)
            seq += 1
        writer.flush()
        if second % 60 == 0:
            out.append((tracemalloc.get_traced_memory()[0] - base) / 2**20)
    tracemalloc.stop()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=int, default=10, help="simulated minutes (10)")
    args = parser.parse_args()
    mib = traced_mib_per_minute(args.minutes)
    for minute, value in enumerate(mib, 1):
        print(f"{minute:3d} min: {value:6.2f} MiB held by the writer")
    print(f"growth: {mib[-1] / len(mib):.2f} MiB a minute at one flush a second")


if __name__ == "__main__":
    main()
