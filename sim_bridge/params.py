"""Every physical parameter of the simulated robot, in one place (SI units: m, kg, s, N).

The module is the hardware's (paper §III-A, Fig. 2; §V-A): four telescoping links 16 cm long
when contracted, joined at four compliant corner nodes; each link is two linear actuators
back to back, at most 2.3 cm/s. In the simulation:

* **Link** — one multibody: its base is the actuator housing (a box that rests on the
  ground); at each end an actuated prismatic joint along the link (the actuator, 0…L), then
  a *free* vertical prismatic joint, then the rod tip. The free vertical joint lets every
  part carry its own weight on its own contacts; without it the rigid frame shares the
  ground's normal force arbitrarily and "the lighter part slides" no longer holds.
* **Node** — a box foot (it cannot roll: a rolling node just rocks the module back and
  forth), carried by the rod tip of one of the links that meet there.
* **Corner** — a fixed constraint between every other rod tip at a node and the node, with
  a force limit: it keeps the square square and pulls it back, yielding above the limit.
  A module's own corner holds up to ``corner_force``; where a tip belongs to a link that
  shares no module with the link carrying the node, the tie is the *connector between two
  modules* and holds only ``inter_module_force`` (a latch that slips above ~250 g-force and
  springs back below it). With rigid connectors, synchronized phases walk T-, comb- and
  ladder-shaped robots as if they were one big module, which the paper's Fig. 8A does not see.
* **Latch** — parts of a robot that started apart (``amorph run --parts``) collide with
  each other, and two modules of different parts latch where a face of one meets the
  opposite face of the other (E to W, N to S, so their frames agree): both of the face's
  node pairs within ``latch_distance`` centre to centre. Node boxes touch at 3 cm, so the
  default 4 cm is "touching, within 1 cm, and no more than about a sixth of a side out of
  line". The latch ties each node pair with a connector (``inter_module_force``, like any
  other), which pulls them together; the latched parts then no longer collide.
* **Stepping** — ``dt`` 1/60 s (3 steps per tick) needs ~30 solver iterations to resolve the
  friction of a line of modules at μ = 1 (fewer than ~15 and the actuators stall).
* **Shared edge** — one link with doubled mass (paper §IV-A): the masses of a link and of a
  node are multiplied by the number of modules that own it, so every module weighs the same.
* **Actuation** — position control at most ``vmax`` with force limit ``actuator_force``.
* **Control** — the actuators take new setpoints every ``tick``; the modules sense, make a
  consensus round and send the setpoints for the next ``control_ticks`` ticks once per
  control step (``control_ticks × tick`` = 0.2 s by default, the modules' control rate).
  With ``pipelined`` the modules answer one control step ahead: the sensors read at the
  start of step k (and the clock of step k+1) go out before step k is simulated, so the
  modules compute step k+1's setpoints while the physics runs step k. That adds one control
  step (0.2 s) between sensing and acting, and lets physics and messaging overlap.

Override any field from a JSON file with ``--params FILE`` (``{"ground_friction": 0.3}``).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from module_node.core.gait import MAX_EXTENSION, VMAX, cycle_seconds
from module_node.wire.messages import MAX_CONTROL_TICKS


#: Robots a world holds at most (``--parts``): a collision group bit each, beside the ground's.
MAX_PARTS = 30


@dataclass(frozen=True)
class BodyParams:
    side: float = 0.16  # link length when contracted: node centre to node centre
    max_extension: float = MAX_EXTENSION  # L: each actuator extends 0…L
    vmax: float = VMAX  # actuator speed limit (hardware: 2.3 cm/s)
    actuator_force: float = 20.0
    corner_force: float = 50.0  # a module's own corner: force limit of the tie (stiff)
    inter_module_force: float = 2.5  # tie between two modules' parts at a shared node: the connector slips above this
    node_half: tuple[float, float, float] = (0.015, 0.015, 0.01)  # box foot
    housing_half: tuple[float, float, float] = (0.05, 0.01, 0.01)  # along, across, height
    rod_half: float = 0.005  # rods carry no collision shape; this sets their inertia
    node_mass: float = 0.03  # per module owning the node
    housing_mass: float = 0.06  # per module owning the link
    rod_mass: float = 0.02  # each moving actuator end, per owning module
    ground_friction: float = 0.6  # Bullet multiplies it by the robot's (1.0)
    robot_friction: float = 1.0
    dt: float = 1.0 / 60.0  # physics step (3 per 0.05 s tick)
    solver_iterations: int = 30  # at dt 1/60: fewer than ~15 under-resolve friction, 20 leave lines across 11 % slow at μ = 1
    non_contact_inner_iterations: int = 4  # joint/constraint sub-iterations: keep ≥ 4
    tick: float = 0.05  # sim seconds between setpoint updates (the clock's tick)
    control_ticks: int = 4  # ticks per control step: sensors, a consensus round, one setpoint message
    gravity: float = 9.81
    pipelined: bool = False  # modules answer one control step ahead (physics and messaging overlap)
    latch_distance: float = 0.04  # node centre to node centre at which two parts' facing nodes latch

    def __post_init__(self):
        if not isinstance(self.pipelined, bool):
            raise ValueError(f"body parameter pipelined must be true or false, got {self.pipelined!r}")
        for f in fields(self):
            if f.name == "pipelined":
                continue
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0
                       for x in vals):
                raise ValueError(f"body parameter {f.name} must be positive and finite, got {v!r}")
        if self.max_extension >= self.side:
            raise ValueError("max_extension must be shorter than the link")
        if not isinstance(self.control_ticks, int) or not 1 <= self.control_ticks <= MAX_CONTROL_TICKS:
            raise ValueError(f"control_ticks must be a whole number 1…{MAX_CONTROL_TICKS}, "
                             f"got {self.control_ticks!r}")
        steps = self.tick / self.dt
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(f"tick ({self.tick}) must be a whole number of steps dt ({self.dt})")

    @property
    def steps_per_tick(self) -> int:
        return int(round(self.tick / self.dt))

    @property
    def cycle_seconds(self) -> float:
        """The gait's period when its peak actuator speed λω equals vmax: 4L/vmax."""
        return cycle_seconds(self.max_extension, self.vmax)

    @property
    def omega(self) -> float:
        return 2.0 * math.pi / self.cycle_seconds

    @property
    def module_mass(self) -> float:
        return 4 * self.node_mass + 4 * (self.housing_mass + 2 * self.rod_mass)

    def with_friction(self, mu: float | None) -> "BodyParams":
        return self if mu is None else replace(self, ground_friction=mu)

    def to_dict(self) -> dict:
        """The fields as JSON has them (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def load_params(path: Path | None) -> BodyParams:
    """Defaults, overridden by the fields of a JSON file; ValueError naming a bad field."""
    if path is None:
        return BodyParams()
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object of parameter names to values")
    known = {f.name for f in fields(BodyParams)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{path}: unknown parameter(s) {unknown}; known: {sorted(known)}")
    data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    try:
        return replace(BodyParams(), **data)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None
