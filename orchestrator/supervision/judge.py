"""Judging a run from what the orchestrator observes of the modules' state messages — it
decides nothing for a module, only when the run is done and what it measured."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from module_node.core import phase_error
from module_node.core.frames import turn_face
from module_node.rounds import PHASE_KEYS, field_count, world_field_offsets
from module_node.core.phase import TARGET_RATIO
from module_node.shapes import components, topology
from module_node.wire.messages import StateMsg


@dataclass
class Observation:
    """What the orchestrator has seen of the modules' states."""

    n: int
    first: dict[int, StateMsg] = field(default_factory=dict)
    latest: dict[int, StateMsg] = field(default_factory=dict)
    rounds: dict[int, dict[int, StateMsg]] = field(default_factory=dict)  # sync: round → msgs
    dropped: int = 0

    def add(self, msg: StateMsg, sync: bool) -> None:
        self.first.setdefault(msg.module, msg)
        prev = self.latest.get(msg.module)
        if prev is None or msg.seq >= prev.seq:
            self.latest[msg.module] = msg
        if sync:
            self.rounds.setdefault(msg.seq, {})[msg.module] = msg


class Judge:
    """Decides, from observations only, when the run is done and what it measured.

    It judges the live modules (all, unless told otherwise): every connected component of
    them must hold one direction, and ε over the edges between live modules (each module's
    offsets from its own direction) must be below 5 % of ε over the same edges at the start.
    After a fault, :meth:`rearm` makes it judge afresh and count the updates it takes.

    ``agree_iter`` and ``phase_iter`` are the current verdicts (since the last fault);
    ``direction_iterations`` and ``phase_t_min`` the run's figures, counted from the start:
    the first update from which every live component held one direction (held until the
    end, or until a process fault found it standing), and the first with ε/ε(0) < 5 %. A
    fault does not move them once reached. Per fault, ``reagreement`` and ``rephase`` hold
    the updates from the fault until agreement (ε < 5 %) again: 0 when the fault found it
    standing and the first judged state after it still shows it (the fault broke nothing);
    from the fault otherwise, also when it was not yet reached at the fault.
    """

    def __init__(self, config, until: str = "phase"):
        self.cfg = config
        self.until = until
        self.sync = config.mode == "sync"
        self.nb = config.shape.neighbours
        self.turn = config.shape.turn  # a module's direction is in its own frame: judged in the world's
        self.agree_iter: float | None = None
        self.phase_iter: float | None = None
        self.ratio: float | None = None
        self.live: set[int] = set(range(config.shape.n))
        self._next_round = 0
        self._since: float = 0.0  # updates at the last rearm
        self._rearmed = False  # a fault happened and re-agreement is not counted yet
        self._rephase = False  # … and the return of ε below 5 % is not counted yet
        self._agree_held = self._phase_held = False  # … and nothing judged since broke it
        self._first_agree: float | None = None  # fixed once a fault finds agreement standing
        self._first_phase: float | None = None
        self._agree_fixed = self._phase_fixed = False
        self.reagreement: list[float] = []  # updates from each fault to agreement again
        self.rephase: list[float] = []  # … and to ε < 5 % again

    def follow(self, events, status) -> None:
        """The robot's topology as the physics reports it in a status message: the detach
        ``events`` (of the run's config) due by its time leave ε, each latched connector of
        its ``latches`` joins it; agreement is judged per part."""
        latches = status.latches
        self.nb = topology(self.cfg.shape.neighbours, [e.modules for e in events if e.at <= status.time + 1e-9],
                           [latches[k:k + 4] for k in range(0, len(latches), 4)])

    def rearm(self, obs: Observation) -> None:
        """Judge afresh from now on (after a fault). Sync: from the first round no module
        had published yet (the latest states are kept in every mode, the rounds not always:
        the processes stop keeping them once a run has converged); earlier ones are let go."""
        if self.sync:
            seen = [m.seq for m in obs.latest.values()] + list(obs.rounds)
            self._next_round = max([self._next_round] + [r + 1 for r in seen])
            for r in [r for r in obs.rounds if r < self._next_round]:
                del obs.rounds[r]
        self._agree_held, self._phase_held = self.agree_iter is not None, self.phase_iter is not None
        self._agree_fixed |= self._agree_held
        self._phase_fixed |= self._phase_held
        self.agree_iter = self.phase_iter = None
        self._since = self.now_iter(obs)
        self._rearmed = self._rephase = True

    @property
    def direction_iterations(self) -> float | None:
        """Updates from the start to the first agreement (see the class docstring)."""
        return self._first_agree if self._agree_fixed else self.agree_iter

    @property
    def phase_t_min(self) -> float | None:
        """Updates from the start to the first ε/ε(0) < 5 % (see the class docstring)."""
        return self._first_phase if self._phase_fixed else self.phase_iter

    def _judge(self, obs: Observation, msgs: dict) -> tuple[bool, float | None]:
        """(agreed within every live component, ε ratio) of one snapshot of live modules."""
        live = sorted(self.live)
        if any(i not in msgs for i in live):
            return False, None
        for comp in components(self.nb, self.live):
            dirs = {turn_face(msgs[i].heading, self.turn[i]) for i in comp}  # the direction it walks, in the world
            if len(dirs) != 1 or 0 in dirs:
                return False, None
        n = self.cfg.shape.n
        nb = np.where(np.isin(self.nb, live), self.nb, -1)
        nb[[i for i in range(n) if i not in self.live]] = -1
        dirs = turn_face(np.array([msgs[i].heading if i in msgs else 0 for i in range(n)]), self.turn)
        worst = 0.0  # the heading gait's two fields: the one furthest from in step
        # the heading gait's fields are the robot's frame's, turned from the world's by each
        # module's own turn less its turn from that frame
        own = np.array([(msgs[i].frame or 0) if i in msgs else 0 for i in range(n)])
        for f in range(field_count(self.cfg.gait)):
            offsets = world_field_offsets(self.cfg.gait, f, dirs, self.turn - own)
            key = PHASE_KEYS[f]
            phi = np.array([getattr(msgs[i], key) if i in msgs else 0.0 for i in range(n)])
            phi0 = np.array([getattr(obs.first[i], key) if i in obs.first else 0.0 for i in range(n)])
            e0 = float(phase_error(phi0, nb, offsets))
            worst = max(worst, float(phase_error(phi, nb, offsets)) / e0 if e0 > 0 else 0.0)
        return True, worst

    def current_ratio(self, obs: Observation) -> float | None:
        """ε/ε(0) of the latest phases, when every live component holds one direction."""
        agreed, ratio = self._judge(obs, obs.latest)
        return ratio if agreed else None

    def _record(self, agreed: bool, ratio: float | None, at: float) -> bool:
        if not agreed:
            self.agree_iter = None  # agreement must hold to count
            self._agree_held = self._phase_held = False  # the fault broke it
            return False
        if self.agree_iter is None:
            self.agree_iter = at
            if not self._agree_fixed:
                self._first_agree = at
            if self._rearmed:
                self.reagreement.append(0.0 if self._agree_held else at - self._since)
                self._rearmed = False
        if self.until == "direction":
            return True
        self.ratio = ratio
        if ratio is None or ratio >= TARGET_RATIO:
            self._phase_held = False
        elif self.phase_iter is None:
            self.phase_iter = at
            if not self._phase_fixed:
                self._first_phase = at
            if self._rephase:
                self.rephase.append(0.0 if self._phase_held else at - self._since)
                self._rephase = False
        return self.phase_iter is not None

    def _round(self, obs: Observation, r: int) -> dict | None:
        """Every live module's state of round r, or None while one is still to come. A
        module that skipped round r (it caught up, as modules do after a restart or a
        hang) stands in with its next one, as its neighbours' barrier takes it."""
        here = obs.rounds.get(r, {})
        msgs = {}
        for i in self.live:
            m = here.get(i)
            if m is None:
                later = [s for s in obs.rounds if s > r and i in obs.rounds[s]]
                if not later:
                    return None
                m = obs.rounds[min(later)][i]
            msgs[i] = m
        return msgs

    def update(self, obs: Observation) -> bool:
        """Fold in what is new; True once agreed and ε/ε(0) < 5 %."""
        if any(i not in obs.first for i in self.live):
            return False
        if self.sync:
            done = self.phase_iter is not None
            while self.live:
                r = self._next_round
                msgs = self._round(obs, r)
                if msgs is None:
                    break
                obs.rounds.pop(r, None)
                self._next_round += 1
                done = self._record(*self._judge(obs, msgs), r)
                if done:
                    break
            return done
        latest = {i: obs.latest[i] for i in self.live if i in obs.latest}
        mean_seq = float(np.mean([m.seq for m in latest.values()])) if latest else 0.0
        return self._record(*self._judge(obs, latest), mean_seq)

    def now_iter(self, obs: Observation) -> float:
        if self.sync:
            return float(self._next_round)
        seqs = [obs.latest[i].seq for i in self.live if i in obs.latest]
        return float(np.mean(seqs)) if seqs else 0.0
