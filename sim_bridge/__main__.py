"""``python -m sim_bridge --robot R --shape S …``: the physics process (PyBullet, DIRECT
unless --gui). Exit codes: 0 on a clean stop, 2 on bad arguments, 3 when the zenoh session
cannot be opened. In ``--secure`` runs the credentials come as ``--user NAME --password-file
PATH``: the path, never the password, is on the command line."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from module_node.sensing import parse_light_spec
from module_node.service import serve
from module_node.shapes import ShapeError, resolve_shape
from module_node.transport import EndpointError, ZenohOptions
from module_node.wire.keys import WireKeyError, check_robot
from sim_bridge.bridge import BridgeConfig, run_bridge
from sim_bridge.events import check_events, parse_event
from sim_bridge.params import load_params
from sim_bridge.task import LoopSettings


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_bridge", description=__doc__.splitlines()[0])
    ap.add_argument("--robot", required=True)
    ap.add_argument("--shape", required=True, help="built-in shape name or shape file")
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--zenoh-config", type=Path)
    ap.add_argument("--user", help="zenoh user name (secure runs)")
    ap.add_argument("--password-file", type=Path,
                    help="file holding the zenoh password (secure runs; never the password itself)")
    ap.add_argument("--light", default="east", help="X,Y, a compass name, or a path X,Y@T;X,Y@T;…")
    ap.add_argument("--friction", type=float, help="ground friction (overrides --params)")
    ap.add_argument("--params", type=Path, help="JSON file overriding body parameters")
    ap.add_argument("--out", type=Path, default=Path("."))
    ap.add_argument("--deadline", type=float, default=LoopSettings.deadline,
                    help="wall seconds a control step waits for every live module's setpoints")
    ap.add_argument("--record-every", type=int, default=LoopSettings.record_every,
                    help="ticks between recorded frames and trajectory rows")
    ap.add_argument("--gui", action="store_true", help="open PyBullet's window (needs a display)")
    ap.add_argument("--event", action="append", default=[], help="topology event detach:A-B@T (repeatable)")
    ap.add_argument("--parts", action="store_true", help="the shape may hold several robots, which latch where they meet")
    args = ap.parse_args(argv)
    try:
        check_robot(args.robot)
        params = load_params(args.params)
        if args.friction is not None:
            if not args.friction > 0:
                raise ValueError(f"--friction must be > 0, got {args.friction}")
            params = params.with_friction(args.friction)
        shape = resolve_shape(args.shape, args.parts)
        events = check_events([parse_event(e, shape) for e in args.event], shape)
        cfg = BridgeConfig(robot=args.robot, shape=shape, events=events,
                           zenoh=ZenohOptions(mode="client", connect=tuple(args.connect),
                                              config_file=args.zenoh_config, user=args.user,
                                              password_file=args.password_file),
                           light=parse_light_spec(args.light), params=params, out=args.out,
                           loop=LoopSettings(deadline=args.deadline, record_every=args.record_every),
                           gui=args.gui)
    except (ValueError, ShapeError, WireKeyError, EndpointError) as exc:
        ap.error(str(exc))
    return serve(lambda stop: run_bridge(cfg, stop), "bridge")

if __name__ == "__main__":
    sys.exit(main())
