#!/usr/bin/env python3
"""An independent reader for StageACT recordings: opens a run.mcap with the Python `mcap`
package (and `mcap-protobuf-support` for the camera), and prints what it found as JSON.

Usage: read_mcap.py RUN.mcap

Output: {"profile", "library", "channels": {topic: {"schema", "schema_encoding",
"message_encoding", "count", "first_ns", "last_ns"}}, "camera": {"frames", "jpeg_ok", "formats",
"sizes": [min, max]}, "events": [{"kind", "stage", "source"}...], "stages": [...],
"summary": {"chunks", "has_statistics", "message_count"}}
"""

import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(path: str) -> None:
    out = {"channels": {}, "camera": {"frames": 0, "jpeg_ok": 0, "formats": [], "sizes": [None, None]},
           "events": [], "stages": []}
    decoder = DecoderFactory()
    decoders = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        out["profile"] = header.profile
        out["library"] = header.library
        summary = reader.get_summary()
        out["summary"] = {
            "chunks": len(summary.chunk_indexes) if summary else 0,
            "has_statistics": bool(summary and summary.statistics),
            "message_count": summary.statistics.message_count if summary and summary.statistics else None,
        }
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            c = out["channels"].setdefault(channel.topic, {
                "schema": schema.name if schema else None,
                "schema_encoding": schema.encoding if schema else None,
                "message_encoding": channel.message_encoding,
                "count": 0, "first_ns": message.log_time, "last_ns": message.log_time})
            c["count"] += 1
            c["last_ns"] = message.log_time
            if channel.message_encoding == "protobuf":
                if schema.id not in decoders:
                    decoders[schema.id] = decoder.decoder_for("protobuf", schema)
                img = decoders[schema.id](message.data)
                cam = out["camera"]
                cam["frames"] += 1
                data = bytes(img.data)
                if data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9":
                    cam["jpeg_ok"] += 1
                if img.format not in cam["formats"]:
                    cam["formats"].append(img.format)
                lo, hi = cam["sizes"]
                cam["sizes"] = [len(data) if lo is None else min(lo, len(data)),
                                len(data) if hi is None else max(hi, len(data))]
            elif channel.topic == "/run/events":
                e = json.loads(message.data)
                out["events"].append({"kind": e["kind"], "stage": e["stage"], "source": e["source"]})
            elif channel.topic == "/run/stage":
                out["stages"].append(json.loads(message.data)["stage"])
            else:
                json.loads(message.data)  # every JSON message must parse
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
