"""Drive a teleassist ``UDPOperator`` from another process: send a small circle as JSON lines.

Start a simulation whose operator is ``teleassist.sim.UDPOperator(port=...)`` and run::

    python3 examples/udp_operator_client.py --port 5005 --duration 5 --rate 200

Each datagram is one JSON line ``{"t", "seq", "engaged", "hands": {hand: {"position", "velocity",
"mode"}}, "variance"}`` with positions [m] and velocities [m/s] in the robot's world frame and ``t`` [s]
this process's clock. ``engaged`` is the clutch / dead-man switch (``false``: no input, the robot's
model carries on; not the same as a silent link); ``mode`` is ``"absolute"`` (a world position),
``"indexed"`` (a device position whose displacement since the clutch press moves the hand) or
``"rate"`` (``velocity`` is a rate command, e.g. a 6-DoF mouse). ``--clutch-period P`` releases the
clutch during the second half of every ``P`` seconds.
A real device (3-D mouse, haptic master, VR controller) would send its own readings the same way.
``--inject-bad`` also sends one message of each kind the receiver must reject (for tests and demos).
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import time


def circle(t: float, centre: list[float], radius: float, period: float) -> tuple[list[float], list[float]]:
    """Position [m] and velocity [m/s] on a circle in the world's y-z plane."""
    w = 2.0 * math.pi / period
    pos = [centre[0], centre[1] + radius * math.cos(w * t), centre[2] + radius * math.sin(w * t)]
    vel = [0.0, -radius * w * math.sin(w * t), radius * w * math.cos(w * t)]
    return pos, vel


def bad_messages(t: float, seq: int, hand: str) -> list[bytes]:
    """One message per rejection reason: malformed, nonfinite, out_of_range, stale, out_of_order."""
    good = {"position": [0.4, 0.0, 0.0], "velocity": [0.0, 0.0, 0.0]}
    return [
        b"{this is not json",
        json.dumps({"t": t, "seq": seq + 1, "hands": {hand: {"position": [0.4, float("nan"), 0.0]}}}).encode(),
        json.dumps({"t": t, "seq": seq + 2, "hands": {hand: {"position": [40.0, 0.0, 0.0]}}}).encode(),
        json.dumps({"t": t - 10.0, "seq": seq + 3, "hands": {hand: good}}).encode(),
        json.dumps({"t": t, "seq": 0, "hands": {hand: good}}).encode(),
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--port", type=int, required=True, help="UDP port of the UDPOperator")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--duration", type=float, default=5.0, help="how long to send [s]")
    parser.add_argument("--rate", type=float, default=200.0, help="messages per second [Hz]")
    parser.add_argument("--hand", default="right")
    parser.add_argument("--centre", type=float, nargs=3, default=[0.38, -0.29, -0.13], metavar=("X", "Y", "Z"))
    parser.add_argument("--radius", type=float, default=0.03, help="[m]")
    parser.add_argument("--period", type=float, default=2.0, help="time per turn [s]")
    parser.add_argument("--variance", type=float, default=1e-4, help="trust sent along [m²]")
    parser.add_argument("--mode", default="absolute", choices=("absolute", "indexed", "rate"))
    parser.add_argument("--clutch-period", type=float, default=0.0, help="release the clutch half of every period [s] (0: always held)")
    parser.add_argument("--inject-bad", action="store_true", help="also send one bad message of each kind")
    args = parser.parse_args(argv)
    if not (args.rate > 0 and args.duration > 0 and 0 < args.port < 65536):
        parser.error("--rate and --duration must be > 0 and --port in 1..65535")

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    seq = 0
    sent_bad = False
    while True:
        t = time.monotonic() - t0
        if t > args.duration:
            break
        pos, vel = circle(t, args.centre, args.radius, args.period)
        seq += 1
        engaged = args.clutch_period <= 0 or (t % args.clutch_period) < 0.5 * args.clutch_period
        hand = {"position": pos, "velocity": vel, "mode": args.mode}
        msg = {"t": t, "seq": seq, "engaged": engaged, "hands": {args.hand: hand}, "variance": args.variance}
        sock.sendto((json.dumps(msg) + "\n").encode(), (args.host, args.port))
        if args.inject_bad and not sent_bad and t > 0.25 * args.duration:
            for raw in bad_messages(t, seq, args.hand):
                sock.sendto(raw, (args.host, args.port))
            seq += 4
            sent_bad = True
        time.sleep(max(0.0, (seq / args.rate) - (time.monotonic() - t0)))
    sock.close()
    print(f"sent {seq} messages in {time.monotonic() - t0:.2f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
