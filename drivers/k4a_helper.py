"""The helper process that drives an Azure Kinect through pyk4a in another interpreter
(pyk4a-bundle needs NumPy 1): its program (:data:`HELPER_SOURCE`), reading its messages
(:func:`read_helper_message`) and checking its interpreter (:func:`helper_problem`).
:class:`~pbhw.drivers.azure_kinect.AzureKinectCamera` runs it.
"""

from __future__ import annotations

import json
import struct
import subprocess
from pathlib import Path
from typing import IO, Any

from pbhw.errors import DeviceDisconnectedError

HELPER_SOURCE = r"""
import json, os, struct, sys, threading
# libk4a logs to stdout: keep the real stdout for the protocol, send fd 1 to stderr.
out = os.fdopen(os.dup(1), "wb")
os.dup2(2, 1)
lock = threading.Lock()
def send(header, *payloads):
    h = json.dumps(header).encode()
    with lock:
        out.write(struct.pack("<I", len(h)) + h)
        for p in payloads:
            out.write(p)
        out.flush()
args = json.loads(sys.argv[1])
try:
    import numpy as np
    import pyk4a
    from pyk4a import PyK4A, PyK4APlayback, Config, ColorResolution, DepthMode, FPS, ImageFormat
except Exception as exc:
    send({"type": "error", "what": "import", "message": repr(exc), "python": sys.executable})
    sys.exit(2)
try:
    if args.get("playback"):
        dev = PyK4APlayback(args["playback"]); dev.open(); calib_json = dev.calibration_raw; serial = "playback"
        read = dev.get_next_capture
    else:
        fps = {5: FPS.FPS_5, 15: FPS.FPS_15, 30: FPS.FPS_30}[args["fps"]]
        cfg = Config(color_resolution=getattr(ColorResolution, "RES_" + args["color"].upper()),
                     color_format=ImageFormat.COLOR_MJPG, depth_mode=getattr(DepthMode, args["depth"]),
                     camera_fps=fps, synchronized_images_only=True)
        kw = {}
        if pyk4a.connected_device_count() == 0:
            raise RuntimeError("libk4a sees no Azure Kinect (check its USB 3 cable and power supply)")
        if args.get("serial"):
            ids = {}
            for i in range(pyk4a.connected_device_count()):
                probe = PyK4A(device_id=i); probe.open(); ids[probe.serial] = i; probe.close()
            if args["serial"] not in ids:
                raise RuntimeError("no Azure Kinect with serial %s; connected: %s" % (args["serial"], sorted(ids)))
            kw["device_id"] = ids[args["serial"]]
        dev = PyK4A(cfg, **kw); dev.start(); calib_json = dev.calibration_raw; serial = dev.serial
        read = dev.get_capture
except Exception as exc:
    send({"type": "error", "what": "open", "message": repr(exc)})
    sys.exit(3)
send({"type": "hello", "calibration_json": calib_json, "serial": serial, "pyk4a": getattr(pyk4a, "__version__", "?")})
def commands():
    for line in sys.stdin:
        cmd = json.loads(line)
        try:
            if args.get("playback"):
                raise RuntimeError("a recording cannot change its exposure")
            locked = cmd["locked"]
            dev.exposure_mode_auto = not locked
            dev.whitebalance_mode_auto = not locked
            if locked:
                dev.exposure = int(cmd["exposure_us"])
                dev.gain = int(cmd["gain"])
                dev.whitebalance = int(cmd["white_balance_K"])
            send({"type": "exposure", "exposure_us": dev.exposure, "gain": dev.gain,
                  "white_balance_K": dev.whitebalance, "auto": bool(dev.exposure_mode_auto)})
        except Exception as exc:
            send({"type": "exposure", "error": repr(exc)})
    sys.exit(0)
threading.Thread(target=commands, daemon=True).start()
while True:
    try:
        cap = read()
    except EOFError:
        send({"type": "end"}); break
    except Exception as exc:
        send({"type": "error", "what": "capture", "message": repr(exc)}); break
    color = bytes(cap.color) if cap.color is not None else b""
    depth = np.ascontiguousarray(cap.depth, dtype="<u2") if cap.depth is not None else None
    dbytes = depth.tobytes() if depth is not None else b""
    try:
        exposure_us = cap.color_exposure_usec  # a recording has none
    except Exception:
        exposure_us = None
    send({"type": "capture", "color_ts_us": cap.color_timestamp_usec, "depth_ts_us": cap.depth_timestamp_usec,
          "exposure_us": exposure_us, "color_len": len(color), "depth_len": len(dbytes),
          "depth_shape": list(depth.shape) if depth is not None else None}, color, dbytes)
"""
"""The helper process's program (run by an interpreter with pyk4a-bundle and numpy<2). On
stdout, messages ``u32 LE header length, JSON header, payloads``: ``hello`` (the factory
calibration JSON, the serial), then one ``capture`` per capture (MJPG colour bytes, then depth
as u16 LE [mm]), ``exposure`` replies, ``end``, or ``error`` (``what``: import, open, capture).
On stdin, one JSON line per exposure command."""


def _read_exact(stream: IO[bytes], n: int) -> bytes:
    data = stream.read(n) if n else b""
    if len(data) != n:
        raise DeviceDisconnectedError("the Kinect helper process ended")
    return data


def read_helper_message(stream: IO[bytes]) -> tuple[dict[str, Any], list[bytes]]:
    """One message of :data:`HELPER_SOURCE` from ``stream``: header and its payloads."""
    (n,) = struct.unpack("<I", _read_exact(stream, 4))
    header = json.loads(_read_exact(stream, n))
    payloads: list[bytes] = []
    if header.get("type") == "capture":
        payloads = [_read_exact(stream, header["color_len"]), _read_exact(stream, header["depth_len"])]
    return header, payloads


def helper_problem(helper_python: str) -> str | None:
    """Why ``helper_python`` cannot run the Kinect helper (None: it imports pyk4a)."""
    if not helper_python:
        return "no [bench.fixed_camera] helper_python (an interpreter with pyk4a-bundle and numpy<2)"
    if not Path(helper_python).exists():
        return f"helper_python {helper_python!r} does not exist"
    try:
        res = subprocess.run([helper_python, "-c", "import pyk4a"], capture_output=True, timeout=30, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"helper_python {helper_python!r} does not run: {exc}"
    if res.returncode != 0:
        last = res.stderr.decode(errors="replace").strip().splitlines()[-1:] or ["?"]
        return f"{helper_python} cannot import pyk4a ({last[0]}); pip install pyk4a-bundle 'numpy<2' there"
    return None
