"""Fault specifications (``--fault``, ``amorph inject``) and what a faulty sensor reports.

Sensor faults act on the module's own reading (direction, confidence):

* ``sensor:ID:stuck:VALUE[:DIR]`` reads VALUE toward DIR (1-4 or a compass name; by
  default the module's real brightest face);
* ``sensor:ID:nan`` reads NaN; ``sensor:ID:noise:SIGMA`` adds N(0, SIGMA²), clipped to
  [0, 1]; ``sensor:ID:clear`` removes the fault.

Process faults, carried out by the orchestrator at T seconds after the modules start:
``kill:ID@T`` (SIGKILL), ``stop:ID@T`` (SIGSTOP, a hang), ``cont:ID@T`` (SIGCONT),
``restart:ID@T`` (a fresh process for that module, with a new random phase).

A reading outside [0, 1] or not finite is no reading at all (see
:meth:`module_node.core.direction.Reading.valid`); a stuck VALUE may be anything, so that
such a sensor can be tested.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from module_node.core.compass import FACE_ANGLES, parse_direction


class FaultSpecError(ValueError):
    """A fault spec that cannot be parsed; the message says which part and why."""


@dataclass(frozen=True)
class SensorFault:
    module: int
    kind: str  # "stuck" | "nan" | "noise" | "clear"
    value: float | None = None  # stuck: the reading; noise: sigma
    direction: int | None = None  # stuck: toward this face, None = the real brightest

    def spec(self) -> str:
        """The spec string, which :func:`parse_fault` reads back as this fault exactly."""
        if self.kind == "stuck":
            tail = f":{_exact(self.value)}" + (f":{self.direction}" if self.direction else "")
        elif self.kind == "noise":
            tail = f":{_exact(self.value)}"
        else:
            tail = ""
        return f"sensor:{self.module}:{self.kind}{tail}"


def _exact(v: float) -> str:
    """``v`` as short as ``:g`` writes it, with every digit it needs to read back the same."""
    short = f"{v:g}"
    return short if float(short) == v else repr(float(v))


PROCESS_KINDS = ("kill", "stop", "cont", "restart")


@dataclass(frozen=True)
class ProcessFault:
    module: int
    kind: str  # kill | stop | cont | restart
    at: float  # seconds after the modules start

    def spec(self) -> str:
        return f"{self.kind}:{self.module}@{self.at:g}"


def parse_fault(text: str, n_modules: int | None = None) -> SensorFault | ProcessFault:
    """Parse a fault spec; ``n_modules`` bounds the module id when given."""
    head = text.strip().split(":", 1)[0]
    if head in PROCESS_KINDS:
        return _parse_process_fault(text, n_modules)
    parts = text.strip().split(":")
    if len(parts) < 3 or parts[0] != "sensor":
        raise FaultSpecError(f"fault {text!r}: expected sensor:ID:stuck:VALUE[:DIR], "
                             "sensor:ID:nan, sensor:ID:noise:SIGMA, sensor:ID:clear, "
                             "kill:ID@T, stop:ID@T, cont:ID@T or restart:ID@T")
    try:
        module = int(parts[1])
    except ValueError:
        raise FaultSpecError(f"fault {text!r}: module id {parts[1]!r} is not a whole number") from None
    _check_id(text, module, n_modules)
    kind, args = parts[2], parts[3:]
    if kind in ("nan", "clear"):
        if args:
            raise FaultSpecError(f"fault {text!r}: sensor:ID:{kind} takes no arguments")
        return SensorFault(module, kind)
    if kind == "stuck":
        if len(args) not in (1, 2):
            raise FaultSpecError(f"fault {text!r}: expected sensor:ID:stuck:VALUE[:DIR]")
        value = _number(text, args[0], "VALUE")
        direction = None
        if len(args) == 2:
            try:
                direction = parse_direction(args[1])
            except ValueError as exc:
                raise FaultSpecError(f"fault {text!r}: {exc}") from None
        return SensorFault(module, "stuck", value, direction)
    if kind == "noise":
        if len(args) != 1:
            raise FaultSpecError(f"fault {text!r}: expected sensor:ID:noise:SIGMA")
        sigma = _number(text, args[0], "SIGMA")
        if not (math.isfinite(sigma) and sigma >= 0):
            raise FaultSpecError(f"fault {text!r}: SIGMA must be a finite number ≥ 0")
        return SensorFault(module, "noise", sigma)
    raise FaultSpecError(f"fault {text!r}: unknown sensor fault {kind!r} "
                         "(stuck, nan, noise or clear)")


def _check_id(text: str, module: int, n_modules: int | None) -> None:
    if module < 0 or (n_modules is not None and module >= n_modules):
        bound = f"is not in 0..{n_modules - 1}" if n_modules else "must be ≥ 0"
        raise FaultSpecError(f"fault {text!r}: module id {module} {bound}")


def _parse_process_fault(text: str, n_modules: int | None) -> ProcessFault:
    kind, _, rest = text.strip().partition(":")
    ident, at_sign, when = rest.partition("@")
    if not at_sign:
        raise FaultSpecError(f"fault {text!r}: expected {kind}:ID@T (T seconds after start)")
    try:
        module = int(ident)
    except ValueError:
        raise FaultSpecError(f"fault {text!r}: module id {ident!r} is not a whole number") from None
    _check_id(text, module, n_modules)
    at = _number(text, when, "T")
    if not (math.isfinite(at) and at >= 0):
        raise FaultSpecError(f"fault {text!r}: T must be a number of seconds ≥ 0")
    return ProcessFault(module, kind, at)


def _number(text: str, token: str, what: str) -> float:
    try:
        return float(token)
    except ValueError:
        raise FaultSpecError(f"fault {text!r}: {what} {token!r} is not a number") from None


def fault_bearing(bearing: float, fault: SensorFault | None) -> float:
    """The light's bearing a module with ``fault`` reads, given the true one: a sensor stuck
    toward a face says the light is straight out of that face; a NaN sensor tells nothing;
    noise on the confidence leaves the bearing as it is."""
    if fault is None or fault.kind in ("clear", "noise"):
        return bearing
    if fault.kind == "stuck":
        return float(FACE_ANGLES[fault.direction]) if fault.direction else bearing
    if fault.kind == "nan":
        return math.nan
    raise ValueError(f"unknown fault kind {fault.kind!r}")


def apply_sensor_fault(direction: int, confidence: float, fault: SensorFault | None,
                       rng: np.random.Generator) -> tuple[int, float]:
    """The reading a sensor with ``fault`` reports, given the true (direction, confidence)."""
    if fault is None or fault.kind == "clear":
        return direction, confidence
    if fault.kind == "stuck":
        return (fault.direction or direction), float(fault.value)
    if fault.kind == "nan":
        return direction, math.nan
    if fault.kind == "noise":
        return direction, float(np.clip(confidence + rng.normal(0.0, fault.value), 0.0, 1.0))
    raise ValueError(f"unknown fault kind {fault.kind!r}")
