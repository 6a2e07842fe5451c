"""Command line of the simulated ALOHA: `python -m flowactor_sim --task transfer_cube --listen tcp/127.0.0.1:7447 --lockstep`.

Runs until SIGINT or SIGTERM, then prints step and render timings on stderr.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from .driver import DEFAULT_ROBOT, Driver, Options
from .scene import TASKS


def parse(argv: list[str]) -> Options:
    p = argparse.ArgumentParser(prog="python -m flowactor_sim", description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=sorted(TASKS), default="transfer_cube")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="advance one tick per complete command set or step query (default)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false", help="50 Hz physics on the wall clock")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; none: no listener)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--robot", type=Path, default=DEFAULT_ROBOT, help="robot file with the topics (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--width", type=int, help="camera width (default: the robot file's)")
    p.add_argument("--height", type=int, help="camera height (default: the robot file's)")
    p.add_argument("--depth", choices=["32FC1", "16UC1"], help="depth encoding (default: the robot file's)")
    p.add_argument("--substeps", type=int, default=10, help="2 ms physics steps per tick (default 10: 50 Hz)")
    p.add_argument("--camera-every", type=int, default=5, help="lockstep: a frame every N ticks (default 5)")
    p.add_argument("--camera-hz", type=float, default=10.0, help="real-time: frames per second at most")
    p.add_argument("--max-ticks", type=int, default=400, help="episode length reported as done (default 400)")
    p.add_argument("--hash", dest="hash_mode", choices=["humble", "jazzy"], default="humble",
                   help="type hash in the rmw_zenoh keys we publish (subscriptions accept both)")
    p.add_argument("--control", default="flowactor/sim", help="prefix of the reset/step keys (default %(default)s)")
    p.add_argument("--stamps", choices=["sim", "wall"], help="header stamps (default: sim in lockstep, wall in real time)")
    p.add_argument("--advance-on", choices=["commands", "step"], default="commands",
                   help="lockstep: advance on every arm's joint_group + joint_single (and step queries), or on step "
                        "queries only")
    a = p.parse_args(argv)
    if a.substeps < 1 or a.camera_every < 1 or a.max_ticks < 1:
        p.error("--substeps, --camera-every and --max-ticks must be at least 1")
    for w in (a.width, a.height):
        if w is not None and not 1 <= w <= 4096:
            p.error("--width and --height must be in 1..4096")
    return Options(task=a.task, lockstep=a.lockstep, listen=a.listen, connect=a.connect, robot=a.robot, seed=a.seed,
                   width=a.width, height=a.height, depth=a.depth, substeps=a.substeps, camera_every=a.camera_every,
                   camera_hz=a.camera_hz, max_ticks=a.max_ticks, hash_mode=a.hash_mode, control=a.control,
                   stamps=a.stamps, advance_on=a.advance_on)


def main(argv: list[str] | None = None) -> int:
    driver = Driver(parse(sys.argv[1:] if argv is None else argv))
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: driver.stop())
    driver.run()
    print(f"flowactor_sim: {driver.timings()}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
