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

from module_node.faults import FaultSpecError
from module_node.link import LinkFaults
from module_node.node import NodeConfig, run_node
from module_node.service import serve
from module_node.transport import DEFAULT_LEASE_MS, EndpointError, ZenohOptions
from module_node.wire.config import SettingError, add_options, from_options, to_argv
from module_node.wire.keys import WireKeyError, check_robot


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


def parse_touching(text: str | None, faces: str | None) -> tuple[int, int, int, int] | None:
    """``--touching F,F,F,F`` (with ``--faces``): the neighbour's own face on each face."""
    if text is None:
        return None
    if faces is None:
        raise ValueError("--touching needs --faces")
    parts = text.split(",")
    try:
        out = tuple(int(p) for p in parts)
    except ValueError:
        raise ValueError(f"--touching {text!r}: faces must be whole numbers") from None
    if len(out) != 4 or any(f not in (-1, 1, 2, 3, 4) for f in out):
        raise ValueError(f"--touching {text!r}: expected four faces E,W,N,S, each 1-4 (-1 for a free face)")
    if [f < 0 for f in out] != [f < 0 for f in parse_faces(faces)]:
        raise ValueError(f"--touching {text!r}: a face is free here exactly where --faces has -1")
    return out  # type: ignore[return-value]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m module_node", description=__doc__.splitlines()[0])
    ap.add_argument("--robot", required=True, help="run id: every key starts amorph/ROBOT/")
    ap.add_argument("--faces", help="neighbour ids on faces E,W,N,S (-1 free); else wait for them over zenoh")
    ap.add_argument("--touching", help="with --faces: the neighbour's own face (1-4: E,W,N,S; -1 free) that "
                                       "touches each face E,W,N,S; default the opposite one (nobody turned)")
    ap.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to (repeatable)")
    ap.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on (repeatable)")
    ap.add_argument("--zenoh-mode", default="client", choices=["client", "peer"])
    ap.add_argument("--zenoh-config", type=Path, help="a zenoh JSON5 config file as the base")
    ap.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS,
                    help="zenoh lease: how soon a hang is noticed")
    ap.add_argument("--user", help="zenoh user name (secure runs)")
    ap.add_argument("--password-file", type=Path,
                    help="file holding the zenoh password (secure runs; never the password itself)")
    ap.add_argument("--loss", type=float, default=0.0, help="lose this share of the neighbour states I receive")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="receive neighbour states this many ms late")
    ap.add_argument("--reorder", type=float, default=0.0, help="let this share of them be overtaken by the next")
    add_options(ap)  # every setting of the module's config, from its fields
    return ap


def config_from_args(args) -> NodeConfig:
    check_robot(args.robot)
    proto = from_options(args)
    zopts = ZenohOptions(mode=args.zenoh_mode, connect=tuple(args.connect), listen=tuple(args.listen),
                         config_file=args.zenoh_config, lease_ms=args.lease_ms, user=args.user,
                         password_file=args.password_file)
    return NodeConfig(robot=args.robot, zenoh=zopts, protocol=proto,
                      faces=parse_faces(args.faces) if args.faces else None,
                      touching=parse_touching(args.touching, args.faces),
                      link=LinkFaults(args.loss, args.delay_ms / 1000.0, args.reorder))


def node_args(config: NodeConfig) -> list[str]:
    """The command-line arguments that make ``python -m module_node`` run ``config``
    (credentials excepted: they come as ``--user``/``--password-file`` from the launcher)."""
    p, z = config.protocol, config.zenoh
    args = ["--robot", config.robot, *to_argv(p), f"--lease-ms={z.lease_ms}", f"--zenoh-mode={z.mode}"]
    if config.faces is not None:
        args.append("--faces=" + ",".join(str(f) for f in config.faces))
    if config.touching is not None:
        args.append("--touching=" + ",".join(str(f) for f in config.touching))
    for e in z.connect:
        args.append(f"--connect={e}")
    for e in z.listen:
        args.append(f"--listen={e}")
    if z.config_file is not None:
        args.append(f"--zenoh-config={z.config_file}")  # a path such as "-x" is not an option
    if not config.link.none:
        args += [f"--loss={config.link.loss!r}", f"--delay-ms={config.link.delay * 1000.0!r}",
                 f"--reorder={config.link.reorder!r}"]
    return args


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        config = config_from_args(args)
    except (ValueError, SettingError, WireKeyError, FaultSpecError, EndpointError, OSError) as exc:
        ap.error(str(exc))  # exits 2
    return serve(lambda stop: run_node(config, stop), f"module {config.module}")


if __name__ == "__main__":
    sys.exit(main())
