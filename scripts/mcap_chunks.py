"""Rewrite an MCAP log with each compression and chunk size; print size and writer CPU.

    .venv/bin/python scripts/mcap_chunks.py runs/<id>/run.mcap

The measurement behind ``recorder.CHUNK_BYTES`` (docs/performance.md). It keeps the
records, channels and schemas, and only changes how they are chunked; it does not close a
chunk every wall second as the recorder does (so small chunks are what a fast run gets).
"""

from __future__ import annotations

import io
import sys
import time

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

SIZES_KIB = (64, 256, 1024, 4096)
COMPRESSIONS = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
                "zstd": CompressionType.ZSTD}


def main(path: str) -> int:
    with open(path, "rb") as f:
        reader = make_reader(f)
        header_meta = list(reader.iter_metadata())
        messages = [(s, c, m) for s, c, m in reader.iter_messages(log_time_order=False)]
    print(f"{path}: {len(messages)} messages\n")
    print("| compression | chunk | size | writer CPU |\n|---|---|---|---|")
    for cname, ctype in COMPRESSIONS.items():
        for kib in SIZES_KIB:
            out = io.BytesIO()
            t0 = time.process_time()
            w = Writer(out, compression=ctype, chunk_size=kib * 1024)
            w.start()
            for meta in header_meta:
                w.add_metadata(meta.name, meta.metadata)
            schemas: dict[int, int] = {}
            channels: dict[int, int] = {}
            for schema, channel, msg in messages:
                if channel.id not in channels:
                    if schema is not None and schema.id not in schemas:
                        schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                               schema.data)
                    channels[channel.id] = w.register_channel(
                        channel.topic, channel.message_encoding,
                        schemas.get(schema.id, 0) if schema else 0, channel.metadata)
                w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time,
                              msg.sequence)
            w.finish()
            cpu = time.process_time() - t0
            print(f"| {cname} | {kib} KiB | {out.tell() / 1e6:.2f} MB | {cpu:.2f} s |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
