"""``python -m module_node --robot R --id I …``: one module as its own OS process.

Everything the module may know comes in here: its id, its faces, zenoh endpoints, update
mode and parameters. Exit codes: 0 on a clean stop (SIGTERM/SIGINT), 2 on bad arguments,
3 when the zenoh session cannot be opened. In ``--secure`` runs the credentials come as
``--user NAME --password-file PATH``: the path, never the password, is on the command line.

:func:`node_args` is the inverse of :func:`config_from_args`: launchers build a module's
command line from its :class:`~module_node.node.NodeConfig` with it, so what a module is
told is written in one place.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from module_node.core import PHASE_RULES, DirectionParams
from module_node.core.direction import DEFAULT_OUTLIER_MARGIN
from module_node.faults import FaultSpecError, SensorFault, parse_fault
from module_node.link import LinkFaults
from module_node.node import NodeConfig, run_node
from module_node.core.adaptive import AdaptiveParams
from module_node.core.rules import DIRECTION_RULES
from module_node.protocol import ARRIVALS, MODES, PHASE_SCHEMES, ProtocolConfig
from module_node.service import serve
from module_node.transport import DEFAULT_LEASE_MS, EndpointError, ZenohOptions
from module_node.wire.keys import WireKeyError, check_robot

_DEFAULT = ProtocolConfig(module=0)
#: The adaptive rule's own parameters, each an option of the module's command line.
ADAPTIVE_OPTIONS = ("stale_limit", "max_age", "hold", "band", "dwell")


def parse_faces(text: str) -> tuple[int, int, int, int]:
    parts = text.split(",")
    if len(parts) != 4:
        raise ValueError(f"--faces {text!r}: expected four ids E,W,N,S (-1 for a free face)")
    try:
        faces = tuple(int(p) for p in parts)
    except ValueError:
        raise ValueError(f"--faces {text!r}: ids must be whole numbers") from None
    if any(f < -1 for f in faces):
        raise ValueError(f"--faces {text!r}: ids must be ≥ 0, or -1 for a free face")
    return faces  # type: ignore[return-value]


def build_parser() -> argparse.ArgumentParser:
    d = _DEFAULT
    ap = argparse.ArgumentParser(prog="python -m module_node", description=__doc__.splitlines()[0])
    ap.add_argument("--robot", required=True, help="run id: every key starts amorph/ROBOT/")
    ap.add_argument("--id", type=int, required=True, help="this module's id")
    ap.add_argument("--faces", help="neighbour ids on faces E,W,N,S (-1 free); else wait for them over zenoh")
    ap.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to (repeatable)")
    ap.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on (repeatable)")
    ap.add_argument("--zenoh-mode", default="client", choices=["client", "peer"])
    ap.add_argument("--zenoh-config", type=Path, help="a zenoh JSON5 config file as the base")
    ap.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS,
                    help="zenoh lease: how soon a hang is noticed")
    ap.add_argument("--user", help="zenoh user name (secure runs)")
    ap.add_argument("--password-file", type=Path,
                    help="file holding the zenoh password (secure runs; never the password itself)")
    ap.add_argument("--mode", default=d.mode, choices=MODES)
    ap.add_argument("--period", type=float, default=d.period, help="seconds between updates (sync: at least)")
    ap.add_argument("--jitter", type=float, default=d.jitter, help="async: relative jitter of the period")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--alpha", type=float, default=d.alpha, help=f"phase gain α (default {d.alpha:g})")
    ap.add_argument("--outlier-margin", type=float, default=DEFAULT_OUTLIER_MARGIN)
    ap.add_argument("--direction", default=d.direction, choices=DIRECTION_RULES,
                    help="the direction rule: the paper's, or the adaptive one")
    a = AdaptiveParams()
    for name in ADAPTIVE_OPTIONS:
        ap.add_argument(f"--{name.replace('_', '-')}", type=type(getattr(a, name)), default=getattr(a, name),
                        help=f"adaptive rule: {name} (module_node/core/adaptive.py)")
    ap.add_argument("--phase-rule", default=d.phase_rule, choices=PHASE_RULES,
                    help="the phase rule: Alg. 1 (paper), or Alg. 1 with learned momentum (accelerated)")
    ap.add_argument("--phases", default=d.phases, choices=PHASE_SCHEMES)
    ap.add_argument("--initial-phase", type=float)
    ap.add_argument("--fault", action="append", default=[], help="sensor fault spec at start (repeatable)")
    ap.add_argument("--loss", type=float, default=0.0, help="lose this share of the neighbour states I receive")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="receive neighbour states this many ms late")
    ap.add_argument("--reorder", type=float, default=0.0, help="let this share of them be overtaken by the next")
    ap.add_argument("--clocked", action="store_true",
                    help="follow the sim clock: a round every --round-steps control steps, "
                         "setpoints for every tick of each step")
    ap.add_argument("--round-steps", type=int, default=d.round_steps)
    ap.add_argument("--gait-l", type=float, default=d.gait_L, help="maximal actuator extension L (m)")
    ap.add_argument("--cycle-seconds", type=float, default=d.cycle_seconds, help="gait period (s)")
    ap.add_argument("--arrive-at", type=float,
                    help="clocked: rest (actuators retracted) once the robot's best reading reaches this")
    ap.add_argument("--arrival", choices=ARRIVALS, default=d.arrival,
                    help="near: rest at --arrive-at; under: rest once the light is under one of the robot's modules")
    return ap


def config_from_args(args) -> NodeConfig:
    check_robot(args.robot)
    faults = []
    for spec in args.fault:
        f = parse_fault(spec)
        if not isinstance(f, SensorFault):
            raise FaultSpecError(f"--fault {spec!r}: a module takes sensor faults only")
        faults.append(f)
    params = DirectionParams(outlier_margin=args.outlier_margin)
    if args.direction == "adaptive":
        params = AdaptiveParams(outlier_margin=args.outlier_margin,
                                **{name: getattr(args, name) for name in ADAPTIVE_OPTIONS})
    proto = ProtocolConfig(module=args.id, mode=args.mode, period=args.period, jitter=args.jitter,
                           seed=args.seed, alpha=args.alpha, direction=args.direction, params=params,
                           phase_rule=args.phase_rule,
                           phases=args.phases, initial_phase=args.initial_phase, faults=tuple(faults),
                           clocked=args.clocked, round_steps=args.round_steps, gait_L=args.gait_l,
                           cycle_seconds=args.cycle_seconds, arrive_at=args.arrive_at,
                           arrival=args.arrival)
    zopts = ZenohOptions(mode=args.zenoh_mode, connect=tuple(args.connect), listen=tuple(args.listen),
                         config_file=args.zenoh_config, lease_ms=args.lease_ms, user=args.user,
                         password_file=args.password_file)
    return NodeConfig(robot=args.robot, zenoh=zopts, protocol=proto,
                      faces=parse_faces(args.faces) if args.faces else None,
                      link=LinkFaults(args.loss, args.delay_ms / 1000.0, args.reorder))


def node_args(config: NodeConfig) -> list[str]:
    """The command-line arguments that make ``python -m module_node`` run ``config``
    (credentials excepted: they come as ``--user``/``--password-file`` from the launcher)."""
    p, z = config.protocol, config.zenoh
    args = ["--robot", config.robot, "--id", str(p.module), "--mode", p.mode,
            "--period", repr(p.period), "--jitter", repr(p.jitter), "--seed", str(p.seed),
            "--alpha", repr(p.alpha), "--outlier-margin", repr(p.params.outlier_margin),
            "--direction", p.direction, "--phase-rule", p.phase_rule,
            "--phases", p.phases, "--lease-ms", str(z.lease_ms), "--zenoh-mode", z.mode,
            "--round-steps", str(p.round_steps), "--gait-l", repr(p.gait_L),
            "--cycle-seconds", repr(p.cycle_seconds)]
    if config.faces is not None:
        args.append("--faces=" + ",".join(str(f) for f in config.faces))
    for e in z.connect:
        args += ["--connect", e]
    for e in z.listen:
        args += ["--listen", e]
    if z.config_file is not None:
        args.append(f"--zenoh-config={z.config_file}")  # a path such as "-x" is not an option
    if p.initial_phase is not None:
        args += ["--initial-phase", repr(p.initial_phase)]
    for f in p.faults:
        args += ["--fault", f.spec()]
    if not config.link.none:
        args += ["--loss", repr(config.link.loss), "--delay-ms", repr(config.link.delay * 1000.0),
                 "--reorder", repr(config.link.reorder)]
    if p.clocked:
        args.append("--clocked")
    if p.arrive_at is not None:
        args += ["--arrive-at", repr(p.arrive_at), "--arrival", p.arrival]
    if p.direction == "adaptive":
        for name in ADAPTIVE_OPTIONS:
            args += [f"--{name.replace('_', '-')}", repr(getattr(p.params, name))]
    return args


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        config = config_from_args(args)
    except (ValueError, WireKeyError, FaultSpecError, EndpointError, OSError) as exc:
        ap.error(str(exc))  # exits 2
    return serve(lambda stop: run_node(config, stop), f"module {config.module}")


if __name__ == "__main__":
    sys.exit(main())
