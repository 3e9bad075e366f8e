#!/usr/bin/env python3
"""The Femto Bolt camera process: frames from the ORBBEC SDK into r2rgen's
iceoryx2 camera service, so that the vendor SDK never runs inside the
runtime (a crash here ends this process; the deploy loop sees a camera
that stops answering and stops the arm).

    pip install iceoryx2==0.10.0 pyorbbecsdk2 numpy
    python3 tools/femto_bolt_publish.py                 # NFOV unbinned 640x576 @ 30 Hz
    python3 tools/femto_bolt_publish.py --synthetic     # no camera: a test pattern

The wire format is r2rgen's (src/drivers/iox.rs, docs/formats.md):
a publish-subscribe service with payload [u8] and the user header
`r2rgen::CameraFrameHeader` (192 bytes, repr(C)), then the depth image
(u16 little-endian, `depth_unit_mm` mm per unit) and the colour image
(RGB8). Colour is aligned to depth by the SDK (AlignFilter to the depth
stream), so both images share the depth intrinsics and the header says
the colour is registered. Stamps are the host's CLOCK_MONOTONIC
(time.monotonic_ns()), corrected for the SDK's frame age.

--synthetic needs only iceoryx2 (no camera, no SDK): r2rgen's tests use it
to check that a Python publisher and the Rust subscriber agree on the
layout byte for byte.
"""

import argparse
import ctypes
import signal
import sys
import time

# NFOV unbinned (vendor hardware specification: 640x576, 75x65 deg)
DEPTH_W, DEPTH_H = 640, 576
WIRE_VERSION = 1
FLAG_COLOUR_REGISTERED = 1


class FrameHeader(ctypes.Structure):
    """r2rgen::CameraFrameHeader, field for field (src/drivers/iox.rs)."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("stamp_ns", ctypes.c_uint64),
        ("depth_width", ctypes.c_uint32),
        ("depth_height", ctypes.c_uint32),
        ("colour_width", ctypes.c_uint32),
        ("colour_height", ctypes.c_uint32),
        ("depth_unit_mm", ctypes.c_double),
        ("fx", ctypes.c_double),
        ("fy", ctypes.c_double),
        ("cx", ctypes.c_double),
        ("cy", ctypes.c_double),
        ("rate_hz", ctypes.c_double),
        ("profile", ctypes.c_uint8 * 64),
        ("camera", ctypes.c_uint8 * 40),
    ]

    @staticmethod
    def type_name():
        return "r2rgen::CameraFrameHeader"


assert ctypes.sizeof(FrameHeader) == 192, ctypes.sizeof(FrameHeader)


def padded(text, n):
    b = text.encode()[:n]
    return (ctypes.c_uint8 * n)(*b)


class Publisher:
    """One camera service (iceoryx2 publish-subscribe, [u8] + FrameHeader)."""

    def __init__(self, service, max_len, root=None, prefix=None):
        import iceoryx2 as iox2

        self.iox2 = iox2
        cfg = iox2.config.default()
        if root:
            cfg.global_cfg.root_path = iox2.Path.new(root.rstrip("/") + "/")
        if prefix:
            cfg.global_cfg.prefix = iox2.FileName.new(prefix)
        self.node = (
            iox2.NodeBuilder.new()
            .config(cfg)
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        self.port = (
            self.node.service_builder(iox2.ServiceName.new(service))
            .publish_subscribe(iox2.Slice[ctypes.c_uint8])
            .user_header(FrameHeader)
            .max_publishers(1)
            .max_subscribers(4)
            .subscriber_max_buffer_size(2)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .enable_safe_overflow(True)
            .open_or_create()
        )
        self.publisher = (
            self.port.publisher_builder()
            .initial_max_slice_len(max_len)
            .max_loaned_samples(1)
            .create()
        )
        self.max_len = max_len

    def subscribers(self):
        return self.port.dynamic_config.number_of_subscribers

    def send(self, header, depth_bytes, colour_bytes):
        n = len(depth_bytes) + len(colour_bytes)
        if n > self.max_len:
            raise ValueError(f"frame {header.seq}: {n} bytes > {self.max_len}")
        sample = self.publisher.loan_slice_uninit(n)
        ctypes.memmove(sample.user_header_ptr, ctypes.byref(header), ctypes.sizeof(header))
        ctypes.memmove(sample.payload_ptr, depth_bytes, len(depth_bytes))
        if colour_bytes:
            ctypes.memmove(sample.payload_ptr + len(depth_bytes), colour_bytes, len(colour_bytes))
        return sample.assume_init().send()


def header(args, seq, stamp_ns, k, colour, registered, unit_mm):
    h = FrameHeader()
    h.version = WIRE_VERSION
    h.flags = FLAG_COLOUR_REGISTERED if registered else 0
    h.seq = seq
    h.stamp_ns = stamp_ns
    h.depth_width, h.depth_height = k["width"], k["height"]
    h.colour_width, h.colour_height = colour
    h.depth_unit_mm = unit_mm
    h.fx, h.fy, h.cx, h.cy = k["fx"], k["fy"], k["cx"], k["cy"]
    h.rate_hz = float(args.fps)
    h.profile = padded(args.profile, 64)
    h.camera = padded(args.camera, 40)
    return h


def synthetic_frames(args):
    """A test pattern whose every byte r2rgen's test can predict: depth at
    pixel i of frame s is 0 when (i + s) % 13 == 0, else 500 + (i * 7 + s) % 3000;
    colour byte j is (j + 3 s) % 251."""
    k = {"width": DEPTH_W, "height": DEPTH_H, "fx": 505.3, "fy": 505.2, "cx": 338.7, "cy": 325.5}
    n = DEPTH_W * DEPTH_H
    seq = 0
    while True:
        depth = (ctypes.c_uint16 * n)()
        for i in range(n):
            depth[i] = 0 if (i + seq) % 13 == 0 else 500 + (i * 7 + seq) % 3000
        colour = bytes((j + 3 * seq) % 251 for j in range(n * 3))
        yield k, bytes(depth), colour, time.monotonic_ns(), 1.0
        seq += 1


def camera_frames(args):
    """Frames of a Femto Bolt through pyorbbecsdk (OrbbecSDK v2)."""
    import numpy as np
    import pyorbbecsdk as ob

    pipeline = ob.Pipeline()
    config = ob.Config()
    depth = pipeline.get_stream_profile_list(ob.OBSensorType.DEPTH_SENSOR).get_video_stream_profile(
        DEPTH_W, DEPTH_H, ob.OBFormat.Y16, args.fps
    )
    config.enable_stream(depth)
    if not args.no_colour:
        colour = pipeline.get_stream_profile_list(ob.OBSensorType.COLOR_SENSOR).get_video_stream_profile(
            args.colour_width, args.colour_height, ob.OBFormat.RGB, args.fps
        )
        config.enable_stream(colour)
        config.set_frame_aggregate_output_mode(ob.OBFrameAggregateOutputMode.FULL_FRAME_REQUIRE)
    pipeline.start(config)
    align = None if args.no_colour else ob.AlignFilter(align_to_stream=ob.OBStreamType.DEPTH_STREAM)
    i = pipeline.get_camera_param().depth_intrinsic
    k = {"width": i.width, "height": i.height, "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}
    print(f"femto bolt: depth {i.width}x{i.height} fx {i.fx:.2f} fy {i.fy:.2f} cx {i.cx:.2f} cy {i.cy:.2f}", file=sys.stderr)
    try:
        while True:
            frames = pipeline.wait_for_frames(1000)
            if frames is None:
                continue
            now_mono, now_wall_us = time.monotonic_ns(), time.time_ns() // 1000
            if align is not None:
                frames = align.process(frames)
                if frames is None:
                    continue
                frames = frames.as_frame_set()
            d = frames.get_depth_frame()
            if d is None:
                continue
            # the SDK's system timestamp is host wall time at arrival (us); its
            # age moves the stamp back, within reason
            age_ns = (now_wall_us - d.get_system_timestamp_us()) * 1000
            stamp = now_mono - age_ns if 0 <= age_ns < 1_000_000_000 else now_mono
            depth_bytes = np.frombuffer(d.get_data(), dtype="<u2").tobytes()
            colour_bytes = b""
            if align is not None:
                c = frames.get_color_frame()
                if c is None or c.get_format() != ob.OBFormat.RGB:
                    continue
                colour_bytes = bytes(c.get_data())
            yield k, depth_bytes, colour_bytes, stamp, float(d.get_depth_scale())
    finally:
        pipeline.stop()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--service", default=None, help="default r2rgen/camera/CAMERA")
    ap.add_argument("--camera", default="head", help="the rig camera's name (header)")
    ap.add_argument("--profile", default="femto_bolt_nfov", help="the camera profile name (header)")
    ap.add_argument("--fps", type=int, default=30, choices=[5, 15, 25, 30])
    ap.add_argument("--colour-width", type=int, default=1280)
    ap.add_argument("--colour-height", type=int, default=720)
    ap.add_argument("--no-colour", action="store_true")
    ap.add_argument("--synthetic", action="store_true", help="no camera: a test pattern (needs only iceoryx2)")
    ap.add_argument("--frames", type=int, default=0, help="stop after N frames (0: until Ctrl-C)")
    ap.add_argument("--wait-subscriber", type=float, default=10.0)
    ap.add_argument("--iox-root", default=None)
    ap.add_argument("--iox-prefix", default=None)
    args = ap.parse_args()
    service = args.service or f"r2rgen/camera/{args.camera}"
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))

    colour_on = args.synthetic or not args.no_colour
    max_len = DEPTH_W * DEPTH_H * 2 + (DEPTH_W * DEPTH_H * 3 if colour_on else 0)
    pub = Publisher(service, max_len, args.iox_root, args.iox_prefix)
    t = time.monotonic()
    while pub.subscribers() == 0 and time.monotonic() - t < args.wait_subscriber and not stop:
        time.sleep(0.005)
    frames = synthetic_frames(args) if args.synthetic else camera_frames(args)
    period = 1.0 / args.fps
    sent, t0 = 0, time.monotonic()
    for k, depth_bytes, colour_bytes, stamp, unit in frames:
        if stop or (args.frames and sent >= args.frames):
            break
        colour = (k["width"], k["height"]) if colour_bytes else (0, 0)
        pub.send(header(args, sent, stamp, k, colour, bool(colour_bytes), unit), depth_bytes, colour_bytes)
        sent += 1
        if args.synthetic:
            time.sleep(max(0.0, t0 + sent * period - time.monotonic()))
    print(f'{{"service": "{service}", "frames_sent": {sent}}}')
    return 130 if stop else 0


if __name__ == "__main__":
    sys.exit(main())
