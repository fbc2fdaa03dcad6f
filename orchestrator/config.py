"""Frozen run configurations: built at the edge (the CLI, or a script through
:func:`consensus_config` and :func:`run_config`), consumed by engines that know no typer.

Bad input raises :class:`ConfigError`, whose message names the option at fault (as the
CLI spells it) and says what was wrong; the CLI prints it and exits 2.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

from module_node.core import PHASE_RULES, AlphaError, DirectionParams, check_alpha, default_alpha
from module_node.core.direction import DEFAULT_OUTLIER_MARGIN
from module_node.faults import FaultSpecError, ProcessFault, SensorFault, parse_fault
from module_node.link import LinkFaults
from module_node.core.rules import DIRECTION_RULES, RULES
from module_node.protocol import ARRIVALS, MODES, PHASE_SCHEMES, SEED_LIMIT, ProtocolConfig
from module_node.rounds import GAITS
from module_node.sensing import Light, LightPath, parse_light, parse_light_path
from module_node.shapes import Shape, ShapeError, resolve_shape
from sim_bridge.events import EventSpecError, TopologyEvent, check_events, parse_event
from sim_bridge.params import MAX_PARTS, BodyParams, load_params
from sim_bridge.task import LoopSettings


class ConfigError(ValueError):
    """Bad input; the message names the option (``--shape …``) and the fault."""


#: Arrived at a light when the robot's best reading is this: 1.0 on the sensor grid is a
#: face within 0.4 module of the light, so the nearest module centre within about 0.9.
DEFAULT_ARRIVE_AT = 1.0
#: The main job's rules (`amorph run`'s defaults): the adaptive direction rule, the
#: accelerated phase rule and the heading gait, which walks toward the light's bearing with
#: both phase fields always in step (docs/results.md, "Toward a light off the axes"). The
#: paper's figures and `amorph consensus` keep the paper's rules.
MAIN_JOB = {"direction": "adaptive", "phase_rule": "accelerated", "gait": "heading"}
#: How long a physics run over processes may take (wall seconds) before it is given up: long
#: enough for any run a user starts on a loaded machine; `amorph run --timeout` changes it.
RUN_TIMEOUT_S = 3600.0


#: Resident memory of one module process, with a margin (numpy + zenoh: about 50 MB,
#: measured from /proc on a running square-3; docs/benchmarks.md).
MODULE_PROCESS_MB = 60


def available_memory_mb() -> float | None:
    """This machine's available memory (MemAvailable, Linux), or None if it cannot tell."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


FEWER_PROCESSES = ("run the consensus in the batch engine (`amorph consensus --engine batch`), or "
                   "fewer modules on each host (--spawn here, `amorph launch` on the others)")


def check_processes_fit(count: int, available_mb: float | None = None,
                        option: str = "--engine processes", advice: str = FEWER_PROCESSES) -> None:
    """Refuse, before anything starts, to run ``count`` module processes on this machine
    when their memory would not fit in what is available (``available_mb``: measured if
    None; unknown means no check). ``option`` names what asked for them, ``advice`` what
    to do instead."""
    avail = available_memory_mb() if available_mb is None else available_mb
    need = count * MODULE_PROCESS_MB
    if avail is not None and need > avail:
        raise ConfigError(
            f"{option}: {count} module processes need about {need / 1024:.1f} GiB "
            f"({MODULE_PROCESS_MB} MB each) and this machine has {avail / 1024:.1f} GiB available; {advice}")


def check_physics_cpu(cpu: int | None, option: str = "--physics-cpu") -> None:
    """Refuse, before anything starts, a CPU for the physics that this command may not use,
    or one that would leave the modules none."""
    if cpu is None:
        return
    if not hasattr(os, "sched_setaffinity"):
        raise ConfigError(f"{option}: this platform cannot place processes on CPUs")
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise ConfigError(f"{option} {cpu}: this command may use CPUs {allowed}")
    if len(allowed) < 2:
        raise ConfigError(f"{option} {cpu}: it is the only CPU this command may use; the modules need another")


#: How long a robot's processes may take to come up (every liveliness token seen): this
#: much, plus READY_PER_MODULE_S a module (they start side by side on a few cores), plus
#: READY_PHYSICS_S where the bridge starts beside them (it imports PyBullet and builds the
#: world before it declares its token).
READY_BASE_S = 20.0
READY_PER_MODULE_S = 0.5
READY_PHYSICS_S = 10.0


def ready_timeout(modules: int, physics: bool = False) -> float:
    """Seconds ``modules`` module processes (and the bridge, with ``physics``) may take to
    come up: 20 + 0.5·n, and 10 more for the physics."""
    return READY_BASE_S + (READY_PHYSICS_S if physics else 0.0) + READY_PER_MODULE_S * modules


def direction_iteration_cap(modules: int) -> int:
    """Updates after which direction consensus is given up on: agreement takes about the
    diameter plus a few waits, so this is a safety net, not a bound anyone meets."""
    return 4 * modules + 20


def phase_iteration_cap(modules: int) -> int:
    """Updates after which phase coordination is given up on (t_min is about 1.2·N on
    squares and 2.7·N on random shapes, Fig. 11)."""
    return 200 * modules + 1000


@dataclass(frozen=True)
class ConsensusConfig:
    """Everything one direction + phase consensus run needs. ``alpha`` None = the default
    1/(max degree + 1); a given α is checked against 0 < α < 1/max degree on creation."""

    shape: Shape
    mode: str = "sync"
    light: Light | LightPath = Light(direction=1)  # a path only for physics runs
    faults: tuple[SensorFault | ProcessFault, ...] = ()
    alpha: float | None = None
    seed: int = 0
    params: DirectionParams = field(default_factory=DirectionParams)
    direction: str = "paper"  # the direction rule (module_node.protocol.DIRECTION_RULES)
    phase_rule: str = "paper"  # the phase rule (module_node.core.phase.PHASE_RULES)
    gait: str = "paper"  # one phase field, or the heading gait's two (module_node.rounds.GAITS)

    def __post_init__(self):
        if self.gait not in GAITS:
            raise ValueError(f"gait must be one of {GAITS}, got {self.gait!r}")
        if self.direction not in DIRECTION_RULES:
            raise ValueError(f"direction must be one of {DIRECTION_RULES}, got {self.direction!r}")
        if self.phase_rule not in PHASE_RULES:
            raise ValueError(f"phase_rule must be one of {PHASE_RULES}, got {self.phase_rule!r}")
        object.__setattr__(self, "params", RULES[self.direction].params(self.params))
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < SEED_LIMIT:
            raise ValueError(f"seed must be a whole number 0 ≤ seed < 2^63, got {self.seed!r}")
        for f in self.faults:
            if not 0 <= f.module < self.shape.n:
                raise ValueError(f"fault {f.spec()}: module id {f.module} is not in "
                                 f"0..{self.shape.n - 1} for shape {self.shape.name}")
        if self.alpha is not None:
            check_alpha(self.alpha, self.shape.max_degree)

    @property
    def sensor_faults(self) -> tuple[SensorFault, ...]:
        return tuple(f for f in self.faults if isinstance(f, SensorFault))

    @property
    def faulty_modules(self) -> frozenset[int]:
        """The modules whose sensor starts faulty: the last sensor fault given for each is
        not ``clear``."""
        last = {f.module: f for f in self.sensor_faults}
        return frozenset(m for m, f in last.items() if f.kind != "clear")

    @property
    def process_faults(self) -> tuple[ProcessFault, ...]:
        return tuple(sorted((f for f in self.faults if isinstance(f, ProcessFault)), key=lambda f: f.at))

    @property
    def effective_alpha(self) -> float:
        """``alpha``, or the shape's own safe default; a shape of several robots may latch
        into any square-grid robot, so it gets the default safe for degree 4."""
        if self.alpha is not None:
            return self.alpha
        return default_alpha(4 if self.shape.parts > 1 else self.shape.max_degree)

    @property
    def max_direction_iterations(self) -> int:
        return direction_iteration_cap(self.shape.n)

    @property
    def max_phase_iterations(self) -> int:
        return phase_iteration_cap(self.shape.n)

    def module_template(self, period: float = ProtocolConfig.period, phases: str = "coordinated",
                        **clocked) -> ProtocolConfig:
        """What every module of this run is told (module id and faults set per module)."""
        return ProtocolConfig(module=0, mode=self.mode, period=period, seed=self.seed,
                              alpha=self.effective_alpha, direction=self.direction, params=self.params,
                              phase_rule=self.phase_rule, phases=phases, gait=self.gait, **clocked)


@dataclass(frozen=True)
class RunConfig:
    """A physics run: the consensus it runs, how long it walks (``warmup`` cycles, then
    ``cycles`` measured), the phase scheme and the body."""

    consensus: ConsensusConfig
    cycles: int = 10
    warmup: int = 1
    phases: str = "coordinated"
    body: BodyParams = field(default_factory=BodyParams)
    params_file: Path | None = None  # where ``body`` came from, handed to the bridge process
    gui: bool = False
    deadline: float = LoopSettings.deadline  # wall seconds a control step waits for setpoints
    arrive_at: float | None = DEFAULT_ARRIVE_AT  # point lights: rest once the best reading is this
    events: tuple[TopologyEvent, ...] = ()  # connectors that open at a sim time
    arrival: str = "near"  # where a point light is reached (module_node.protocol.ARRIVALS)

    def __post_init__(self):
        object.__setattr__(self, "events", check_events(self.events, self.consensus.shape))
        if self.phases not in PHASE_SCHEMES:
            raise ValueError(f"phases must be one of {PHASE_SCHEMES}, got {self.phases!r}")
        if self.cycles < 1 or self.warmup < 0:
            raise ValueError("cycles must be ≥ 1 and warmup ≥ 0")
        if self.arrive_at is not None and not 0 < self.arrive_at <= 1:
            raise ValueError(f"arrive_at must be in (0, 1], got {self.arrive_at!r}")

    @property
    def ticks(self) -> int:
        return int(math.ceil((self.warmup + self.cycles) * self.body.cycle_seconds / self.body.tick))

    def module_template(self) -> ProtocolConfig:
        """What every module of this run is told: rounds on the sim clock, this body's gait,
        and when it has arrived (a far light, in a compass direction, is never reached)."""
        reachable = not self.consensus.light.direction
        return self.consensus.module_template(phases=self.phases, clocked=True,
                                              gait_L=self.body.max_extension,
                                              cycle_seconds=self.body.cycle_seconds,
                                              arrive_at=self.arrive_at if reachable else None,
                                              arrival=self.arrival)


@dataclass(frozen=True)
class ProcessOptions:
    """How the module-process engines run (beyond what the run's config says).

    ``listen``: endpoints of the hosting session (default a free loopback port);
    ``spawn``: which module ids to start here (None: all; others are started elsewhere,
    e.g. by `amorph launch` on another host); ``external``: module ids this command does
    not start but waits for (a module in another language, or on hardware, that takes its
    place in the robot; ``--external``), up to ``external_wait`` seconds; ``prefix``:
    command prefix for spawned modules.
    """

    robot: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None
    timeout: float = 120.0
    hold: float = 0.0
    period: float = ProtocolConfig.period
    spawn: frozenset[int] | None = None
    external: frozenset[int] = frozenset()
    external_wait: float = 60.0
    prefix: tuple[str, ...] = ()
    ready_timeout: float | None = None
    sense_interval: float = 0.5
    live: bool = False
    until: str = "phase"  # "phase": agreed and ε < 5 %; "direction": agreed
    link: LinkFaults = field(default_factory=LinkFaults)  # injected where every module receives
    secure: bool = False  # per-run credentials and access control (supervision/secure.py)
    physics_cpu: int | None = None  # amorph run: the CPU the physics has to itself (check_physics_cpu)

    def local_ids(self, n: int) -> list[int]:
        """The module ids of a robot of ``n`` whose processes this host starts: ``spawn``
        (None: all), less the ``external`` ones."""
        return [i for i in (range(n) if self.spawn is None else sorted(self.spawn)) if i not in self.external]

    def local_modules(self, n: int) -> int:
        """How many of a robot's ``n`` module processes this host starts."""
        return len(self.local_ids(n))

    def ready_deadline(self, n: int, physics: bool = False) -> float:
        """Seconds the ``n`` modules (and, for a physics run, the bridge) have to come up:
        ``ready_timeout``, or :func:`ready_timeout`."""
        return self.ready_timeout or ready_timeout(n, physics)


# ---- built from text, as the CLI and scripts give it ---------------------------------------

def shape_of(spec: str, parts: bool = False, option: str = "--shape") -> Shape:
    """The shape ``spec`` names; ConfigError naming ``option`` and what is wrong (a shape
    file's line and column)."""
    try:
        return resolve_shape(spec, parts)
    except ShapeError as exc:
        raise ConfigError(f"{option} {exc}") from None


def consensus_config(shape: str | Shape, mode: str = "sync", light: str = "east",
                     faults=(), alpha: float | None = None, seed: int = 0,
                     outlier_margin: float = DEFAULT_OUTLIER_MARGIN, direction: str = "paper",
                     phase_rule: str = "paper", parts: bool = False, gait: str = "paper") -> ConsensusConfig:
    """A :class:`ConsensusConfig` from text: a shape name or file (or a Shape), a light
    ``X,Y`` or compass name, fault specs; ``parts``: the shape may hold several robots.
    Raises :class:`ConfigError`."""
    s = shape if isinstance(shape, Shape) else shape_of(shape, parts)
    try:
        lt = parse_light(light)
    except ValueError as exc:
        raise ConfigError(f"--light: {exc}") from None
    try:
        fs = tuple(parse_fault(f, s.n) for f in faults)
    except FaultSpecError as exc:
        raise ConfigError(f"--fault: {exc}") from None
    try:
        params = DirectionParams(outlier_margin=outlier_margin)
    except ValueError as exc:
        raise ConfigError(f"--outlier-margin: {exc}") from None
    if mode not in MODES:
        raise ConfigError(f"--mode: expected one of {', '.join(MODES)}, got {mode!r}")
    if direction not in DIRECTION_RULES:
        raise ConfigError(f"--direction: expected one of {', '.join(DIRECTION_RULES)}, got {direction!r}")
    if phase_rule not in PHASE_RULES:
        raise ConfigError(f"--phase-rule: expected one of {', '.join(PHASE_RULES)}, got {phase_rule!r}")
    if gait not in GAITS:
        raise ConfigError(f"--gait: expected one of {', '.join(GAITS)}, got {gait!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < SEED_LIMIT:
        raise ConfigError(f"--seed: expected a whole number 0 ≤ seed < 2^63, got {seed!r}")
    try:
        return ConsensusConfig(shape=s, mode=mode, light=lt, faults=fs, alpha=alpha, seed=seed,
                               params=params, direction=direction, phase_rule=phase_rule, gait=gait)
    except AlphaError as exc:
        raise ConfigError(f"--alpha: {exc}") from None


def run_config(consensus: ConsensusConfig, cycles: int = 10, warmup: int = 1,
               phases: str = "coordinated", friction: float | None = None,
               params: Path | None = None, gui: bool = False,
               light_path: str | None = None, arrive_at: float | None = DEFAULT_ARRIVE_AT,
               events=(), arrival: str = "near") -> RunConfig:
    """A :class:`RunConfig`; ``params`` a JSON file of body parameters; ``light_path``
    ``X,Y@T;…`` a light that moves on the sim clock (instead of the consensus config's
    fixed one). Raises ConfigError."""
    if light_path is not None:
        try:
            consensus = replace(consensus, light=parse_light_path(light_path))
        except ValueError as exc:
            raise ConfigError(f"--light-path: {exc}") from None
    try:
        body = load_params(params)
    except ValueError as exc:
        raise ConfigError(f"--params: {exc}") from None
    if friction is not None and not (math.isfinite(friction) and friction > 0):
        raise ConfigError(f"--friction: must be a number > 0, got {friction}")
    body = body.with_friction(friction)
    if phases not in PHASE_SCHEMES:
        raise ConfigError(f"--phases: expected one of {', '.join(PHASE_SCHEMES)}, got {phases!r}")
    if cycles < 1 or warmup < 0:
        raise ConfigError(f"--cycles/--warmup: need cycles ≥ 1 and warmup ≥ 0, got {cycles}, {warmup}")
    if arrive_at is not None and not (math.isfinite(arrive_at) and 0 < arrive_at <= 1):
        raise ConfigError(f"--arrive-at: expected a reading in (0, 1], got {arrive_at!r}")
    if arrival not in ARRIVALS:
        raise ConfigError(f"--arrival: expected one of {', '.join(ARRIVALS)}, got {arrival!r}")
    if consensus.shape.parts > MAX_PARTS:
        raise ConfigError(f"--shape {consensus.shape.name}: holds {consensus.shape.parts} robots; the physics "
                          f"takes at most {MAX_PARTS}")
    try:
        evs = check_events([parse_event(e, consensus.shape) for e in events], consensus.shape)
    except EventSpecError as exc:
        raise ConfigError(f"--event: {exc}") from None
    rc = RunConfig(consensus=consensus, cycles=cycles, warmup=warmup, phases=phases, body=body,
                   params_file=params, gui=gui, arrive_at=arrive_at, events=evs, arrival=arrival)
    end = rc.ticks * body.tick  # sim seconds: a fault or event due later would never happen
    for option, due in (("--fault", consensus.process_faults), ("--event", evs)):
        for x in due:
            if x.at > end:
                raise ConfigError(f"{option} {x.spec()}: due at {x.at:g} s, after the run ends at "
                                  f"{end:g} sim seconds (--warmup + --cycles gait cycles)")
    return rc
