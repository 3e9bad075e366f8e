#!/usr/bin/env python3
"""Check that an r2rgen bundle's MCAP opens with the Python `mcap` package.

CI runs it after `pip install mcap`: every topic a bundle promises must be
present with the right schema and encodings, one message per frame.
Usage: python3 tools/check_mcap.py BUNDLE_DIR
"""
import collections
import pathlib
import sys

from mcap.reader import make_reader

EXPECTED = {
    "/camera/depth": ("foxglove.RawImage", "protobuf", "protobuf"),
    "/camera/color": ("foxglove.RawImage", "protobuf", "protobuf"),
    "/camera/calibration": ("foxglove.CameraCalibration", "protobuf", "protobuf"),
    "/tf": ("foxglove.FrameTransforms", "protobuf", "protobuf"),
    "/robot/state": ("r2rgen.Arms", "jsonschema", "json"),
    "/robot/action": ("r2rgen.Arms", "jsonschema", "json"),
}


def check(path):
    counts = collections.Counter()
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            want = EXPECTED.get(channel.topic)
            if want is None:
                raise SystemExit(f"{path}: unexpected topic {channel.topic}")
            got = (schema.name, schema.encoding, channel.message_encoding)
            if got != want:
                raise SystemExit(f"{path}: {channel.topic} has {got}, expected {want}")
            if not message.data:
                raise SystemExit(f"{path}: {channel.topic} message {message.sequence} is empty")
            counts[channel.topic] += 1
    missing = set(EXPECTED) - set(counts)
    if missing:
        raise SystemExit(f"{path}: missing topics {sorted(missing)}")
    if len(set(counts.values())) != 1:
        raise SystemExit(f"{path}: topics have different message counts {dict(counts)}")
    print(f"{path}: ok, {next(iter(counts.values()))} frames on {len(counts)} topics")


def main():
    bundle = pathlib.Path(sys.argv[1])
    files = sorted(bundle.glob("recording*.mcap"))
    if not files:
        raise SystemExit(f"{bundle}: no recording*.mcap")
    for p in files:
        check(p)


if __name__ == "__main__":
    main()
