"""Reads a GeoGS session log with the Python MCAP library, as third-party tools do, and prints
a JSON summary: per-topic counts and schemas, and the decoded camera images (decoded with the
Foxglove protobuf schema embedded in the file). Works on logs cut short by a crash: without a
summary section the file is scanned linearly up to its last complete record.

usage: read_mcap.py LOG.mcap
"""
import io
import json
import sys

from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory


def messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        try:
            summary = reader.get_summary()
        except Exception:
            summary = None
        if summary is not None:
            yield "summary", None, None
            yield from reader.iter_messages()
            return
    # No summary (the writer was killed): read linearly, stop at the torn end.
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            # In file order: sorting by log time would read to the torn end before yielding.
            yield from reader.iter_messages(log_time_order=False)
        except Exception as e:  # the last, incomplete record
            yield "truncated", str(e), None


def main():
    out = {"topics": {}, "schemas": {}, "images": [], "summary": False, "truncated": None}
    factory = DecoderFactory()
    for item in messages(sys.argv[1]):
        if item[0] == "summary":
            out["summary"] = True
            continue
        if item[0] == "truncated":
            out["truncated"] = item[1]
            continue
        schema, channel, message = item
        out["topics"][channel.topic] = out["topics"].get(channel.topic, 0) + 1
        out["schemas"][channel.topic] = schema.name if schema else ""
        if channel.topic == "/camera/image":
            from PIL import Image  # scikit-image brings Pillow

            decoded = factory.decoder_for(channel.message_encoding, schema)(message.data)
            img = Image.open(io.BytesIO(decoded.data))
            out["images"].append(
                {
                    "format": decoded.format,
                    "frame_id": decoded.frame_id,
                    "stamp": decoded.timestamp.seconds + decoded.timestamp.nanos * 1e-9,
                    "size": list(img.size),
                }
            )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
