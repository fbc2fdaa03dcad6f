"""``--secure``: per-run credentials, and the access rules the orchestrator's router holds.

Every process of a run has its own zenoh user: ``module-<id>`` for each module, ``bridge``,
and ``orchestrator`` (the router itself, and any observer given its password). Passwords
are drawn with :mod:`secrets` for each run and written to the run's private directory
(0700, files 0600): ``users.txt`` is the router's usrpwd dictionary, ``<user>.password``
one process's password. A child process gets ``--user NAME --password-file PATH``: the
path, never the password, is on its command line (and so in ``ps``).

The router then refuses any link that does not authenticate, and its access control
denies whatever these rules do not allow (zenoh applies them where traffic crosses the
router; modules and the bridge are its clients, with scouting and gossip off, so nothing
bypasses it):

* a module puts only its own state and setpoints (``act``), answers queries only on its
  own ``state``/``info``, declares only its own liveliness token; it subscribes to, and
  receives, only its neighbours' state and liveliness and its own inputs (sense, faces,
  fault, clock), and may ask its neighbours for their last state; for a shape of several robots (``--parts``), its neighbours are every
  module it may ever latch to (:func:`possible_neighbours`), so the rules stand as the
  robots meet;
* the bridge puts sense, faces, clock and sim status, and hears setpoints, the start
  signal and liveliness;
* only the orchestrator may do anything else under ``amorph/<robot>/``.

Rules are checked by inclusion of the message's key expression, so a wildcard query from
the orchestrator (``mod/*/info``) needs a wildcard rule toward the module, and a module's
publishers must be told of wildcard subscribers (egress ``declare_subscriber``; a
declaration carries no data) or they send nothing at all.
"""
from __future__ import annotations

import os
import secrets
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from module_node.transport import ZenohOptions
from module_node.wire.keys import BRIDGE, Keys

ORCHESTRATOR_USER = "orchestrator"
BRIDGE_USER = "bridge"
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


def module_user(module: int) -> str:
    return f"module-{int(module)}"


@dataclass(frozen=True)
class Credentials:
    """The users of one run and where their passwords are (see :func:`create_credentials`)."""

    dir: Path
    users: tuple[str, ...]

    @classmethod
    def from_dir(cls, directory: Path) -> "Credentials":
        """The credentials a run wrote into ``directory`` (run.json names it)."""
        lines = (Path(directory) / "users.txt").read_text().splitlines()
        return cls(Path(directory), tuple(line.split(":", 1)[0] for line in lines if line))

    @property
    def dictionary_file(self) -> Path:
        return self.dir / "users.txt"

    def password_file(self, user: str) -> Path:
        if user not in self.users:
            raise KeyError(f"no user {user!r} in this run")
        return self.dir / f"{user}.password"

    def args(self, user: str) -> list[str]:
        """Command-line arguments giving a child process its credentials."""
        return ["--user", user, f"--password-file={self.password_file(user)}"]

    def client(self, user: str, connect: tuple[str, ...], **kw) -> ZenohOptions:
        """Options of a client session logging in as ``user``."""
        return ZenohOptions(mode="client", connect=connect, user=user,
                            password_file=self.password_file(user), **kw)


def create_credentials(directory: Path, modules) -> Credentials:
    """Fresh random passwords for every module, the bridge and the orchestrator, written
    into ``directory`` (which must exist and be private to this user)."""
    users = (ORCHESTRATOR_USER, BRIDGE_USER, *(module_user(i) for i in modules))
    passwords = {u: secrets.token_urlsafe(24) for u in users}  # no ':' or newline in these
    creds = Credentials(Path(directory), users)
    _write_private(creds.dictionary_file, "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    for u, p in passwords.items():
        _write_private(creds.password_file(u), p + "\n")
    return creds


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)


def access_control(keys: Keys, neighbours) -> dict:
    """zenoh's ``access_control`` section for a robot whose module ``i`` touches the ids in
    ``neighbours[i]`` (-1 for a free face). Default deny; see the module docstring."""
    rules, subjects, policies = [], [], []

    def policy(user: str, *allowed: tuple[str, list[str], list[str]]) -> None:
        ids = []
        for flow, messages, key_exprs in allowed:
            if not key_exprs:  # a lone module has no neighbour to hear
                continue
            ids.append(f"{user}:{flow}:{'+'.join(messages)}")
            rules.append({"id": ids[-1], "permission": "allow", "flows": [flow],
                          "messages": messages, "key_exprs": sorted(set(key_exprs))})
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "rules": ids, "subjects": [user]})

    k = keys
    for i, faces in enumerate(neighbours):
        nbs = sorted({int(j) for j in faces if j >= 0 and j != i})
        hears = [*k.module_inputs(i), *(k.state(j) for j in nbs)]
        policy(module_user(i),
               ("ingress", ["put"], [k.state(i), k.act(i)]),
               ("ingress", ["declare_queryable", "reply"], [k.state(i), k.info(i)]),
               ("egress", ["query"], [k.all_states(), k.all_infos()]),
               ("ingress", ["liveliness_token"], [k.alive(i)]),
               ("ingress", ["declare_subscriber"], hears),
               ("egress", ["put"], hears),
               ("egress", ["declare_subscriber"], [k.everything()]),
               ("ingress", ["query"], [k.state(j) for j in nbs]),
               ("egress", ["reply"], [k.state(j) for j in nbs]),
               ("ingress", ["declare_liveliness_subscriber"], [k.alive(j) for j in nbs]),
               ("egress", ["liveliness_token"], [k.alive(j) for j in nbs]))
    bridge_hears = [k.all_acts(), k.sim_control()]
    policy(BRIDGE_USER,
           ("ingress", ["put"], [k.all_senses(), k.all_faces(), k.clock(), k.sim_status()]),
           ("ingress", ["declare_subscriber"], bridge_hears),
           ("egress", ["put"], bridge_hears),
           ("egress", ["declare_subscriber"], [k.everything()]),
           ("ingress", ["liveliness_token"], [k.alive(BRIDGE)]),
           ("ingress", ["declare_liveliness_subscriber"], [k.all_alive()]),
           ("egress", ["liveliness_token"], [k.all_alive()]))
    policy(ORCHESTRATOR_USER, ("ingress", _ALL_MESSAGES, [k.everything()]),
           ("egress", _ALL_MESSAGES, [k.everything()]))
    return {"enabled": True, "default_permission": "deny",
            "rules": rules, "subjects": subjects, "policies": policies}


def possible_neighbours(shape) -> list[list[int]]:
    """Whom each module may ever touch: its neighbours in the shape, and, where the shape
    holds several robots (``amorph run --parts``), every module of the other robots, since
    any of them may latch to it. The rules are set once, for every possible neighbour: the
    router's access control is not changed while the robot runs."""
    part = shape.part_of
    out = []
    for i, faces in enumerate(shape.neighbours):
        others = np.flatnonzero(part != part[i]).tolist()
        out.append(sorted({int(j) for j in faces if j >= 0} | set(others)))
    return out


def router_options(base: ZenohOptions, creds: Credentials, keys: Keys, neighbours) -> ZenohOptions:
    """``base`` (the hosting router's options) with authentication and access control."""
    return replace(base, user=ORCHESTRATOR_USER, password_file=creds.password_file(ORCHESTRATOR_USER),
                   dictionary_file=creds.dictionary_file,
                   access_control=access_control(keys, neighbours))
