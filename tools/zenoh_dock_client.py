#!/usr/bin/env python3
"""A docking client for `r2rgen serve`, written against the protocol table
in the README with the Python `eclipse-zenoh` package (not r2rgen's code):
it connects to the service, sends one dock event, prints every status
message, the ack and the result as JSON lines, and exits 0 when the
result's outcome is the one expected.

    pip install eclipse-zenoh==1.10.2
    python3 tools/zenoh_dock_client.py --connect tcp/127.0.0.1:7447 \
        --point table_a --map-from-base 0.02 -0.03 0.05

Options: --prefix/--robot (default r2rgen/robot1), --request-id (default
py-<time>-<pid>, new each run), --seed,
--ros2 (send the JSON as a CDR std_msgs/msg/String, as a ROS 2 node does
through zenoh-bridge-ros2dds), --expect OUTCOME (default success),
--timeout seconds.
"""

import argparse
import json
import os
import struct
import sys
import threading
import time

import zenoh


def ros_string(text: str) -> bytes:
    """CDR (little-endian) of std_msgs/msg/String: encapsulation header,
    uint32 length counting the NUL, the bytes, the NUL."""
    data = text.encode("utf-8") + b"\0"
    return b"\x00\x01\x00\x00" + struct.pack("<I", len(data)) + data


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--prefix", default="r2rgen")
    ap.add_argument("--robot", default="robot1")
    ap.add_argument("--point", default="table_a")
    # a fresh id per run: the service refuses an id it has seen (and one
    # whose log exists), so a fixed default failed on the second run
    ap.add_argument("--request-id", default=None)
    ap.add_argument("--map-from-base", nargs=3, type=float, default=[0.0, 0.0, 0.0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ros2", action="store_true")
    ap.add_argument("--expect", default="success")
    ap.add_argument("--timeout", type=float, default=300.0)
    a = ap.parse_args()
    if a.request_id is None:
        a.request_id = f"py-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    base = f"{a.prefix}/{a.robot}"
    done = threading.Event()
    got = {}

    with zenoh.open(conf) as session:
        def on_status(sample):
            # status and result arrive on different subscribers' threads: a
            # status published before the result can be delivered after it;
            # the result stays the last line printed
            if not done.is_set():
                print(json.dumps({"status": json.loads(sample.payload.to_bytes())}), flush=True)

        def on_ack(sample):
            ack = json.loads(sample.payload.to_bytes())
            if ack.get("request_id") == a.request_id:
                print(json.dumps({"ack": ack}), flush=True)
                got["ack"] = ack
                if not ack["accepted"]:
                    done.set()

        def on_result(sample):
            r = json.loads(sample.payload.to_bytes())
            if r.get("request_id") == a.request_id:
                print(json.dumps({"result": r}), flush=True)
                got["result"] = r
                done.set()

        subs = [
            session.declare_subscriber(f"{base}/status", on_status),
            session.declare_subscriber(f"{base}/ack", on_ack),
            session.declare_subscriber(f"{base}/result", on_result),
        ]
        # wait until the service is reachable: its liveliness token
        t0 = time.time()
        while True:
            alive = list(session.liveliness().get(f"{base}/alive", timeout=2.0))
            if any(r.ok is not None for r in alive):
                break
            if time.time() - t0 > 30:
                print("client: no liveliness token on " + base + "/alive", file=sys.stderr)
                return 1
            time.sleep(0.2)
        req = json.dumps({
            "version": 1,
            "request_id": a.request_id,
            "point": a.point,
            "map_from_base": a.map_from_base,
            "seed": a.seed,
        })
        payload = ros_string(req) if a.ros2 else req.encode("utf-8")
        session.put(f"{base}/dock", payload)
        if not done.wait(a.timeout):
            print("client: no result within the timeout", file=sys.stderr)
            return 1
        del subs
    if "result" not in got:
        print("client: refused: " + str(got.get("ack")), file=sys.stderr)
        return 0 if a.expect == "refused" else 1
    outcome = got["result"]["outcome"]
    if outcome != a.expect:
        print(f"client: outcome {outcome}, expected {a.expect}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
