"""A conformance checker that any engine's result (batch or processes) can be run through.

It judges a :class:`~orchestrator.summary.Summary`: everyone agreed; the agreed direction is
that of the highest-confidence non-outlier module (rule 1 of §IV-B applied to the sensed
readings); and the phase offsets are satisfied (ε(final)/ε(initial) < 5 %, §V-E).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from module_node.core import desired_offsets, own_outlier, phase_error
from module_node.core.direction import DEFAULT_OUTLIER_MARGIN
from module_node.core.phase import TARGET_RATIO
from module_node.sensing import Light, sense_grid
from orchestrator.summary import Summary


def winning_modules(confidence, neighbours, margin: float) -> np.ndarray:
    """The modules with the highest non-outlier reading (several only on an exact tie).

    ``confidence`` holds NaN for a module with no valid reading; ``neighbours`` (N, 4).
    """
    conf = np.asarray(confidence, float)
    return _winners(conf, np.isfinite(conf) & ~_outliers(conf, np.asarray(neighbours), margin))


def _outliers(conf: np.ndarray, nb: np.ndarray, margin: float) -> np.ndarray:
    return own_outlier(conf, np.where(nb >= 0, conf[np.where(nb >= 0, nb, 0)], np.nan), margin)


def _winners(conf: np.ndarray, ok: np.ndarray) -> np.ndarray:
    if not ok.any():
        return np.zeros(0, np.int64)
    return np.flatnonzero(ok & (conf == conf[ok].max()))


def expected_directions(direction, confidence, neighbours, margin: float) -> set[int]:
    """Directions of the highest non-outlier readings (several only on an exact tie)."""
    return {int(np.asarray(direction)[m]) for m in winning_modules(confidence, neighbours, margin)}


def expected_directions_of(direction, confidence, neighbours, starts, margin: float) -> list[set[int]]:
    """:func:`expected_directions` of each robot of a fleet, with rule 1 judged over all
    their modules at once: ``direction``, ``confidence`` (M,) and ``neighbours`` (M, 4, global
    ids) of every module, robot t's from ``starts[t]`` (as :class:`~orchestrator.engines.batch.Fleet`
    holds them)."""
    conf, direction = np.asarray(confidence, float), np.asarray(direction)
    ok = np.isfinite(conf) & ~_outliers(conf, np.asarray(neighbours), margin)
    ends = np.append(np.asarray(starts)[1:], conf.size)
    return [{int(direction[a + m]) for m in _winners(conf[a:b], ok[a:b])} for a, b in zip(starts, ends)]


def unique_winner_light(shape) -> Light:
    """A point light whose highest reading on ``shape`` is unique (one expected direction)
    and that not every module already points toward, so agreement has work to do."""
    lo, hi = shape.positions.min(axis=0) - 2, shape.positions.max(axis=0) + 2
    for x in np.arange(lo[0], hi[0] + 0.01, 0.5):
        for y in np.arange(lo[1], hi[1] + 0.01, 0.5):
            d, c = sense_grid(Light(float(x), float(y)), shape.positions)
            exp = expected_directions(d, c, shape.neighbours, DEFAULT_OUTLIER_MARGIN)
            if len(exp) == 1 and (shape.n == 1 or len(set(d)) > 1):
                return Light(float(x), float(y))
    raise ValueError(f"no light with a unique winner for {shape.name}")


@dataclass
class Conformance:
    agreed: bool
    expected: set[int]
    direction_ok: bool
    phase_error_ratio: float | None
    phase_ok: bool
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def check_summary(summary: Summary | dict, margin: float | None = None) -> Conformance:
    """Check a run's summary (a :class:`Summary`, or the dict of ``summary.json``).
    ``margin`` defaults to the one the run recorded."""
    s = Summary.coerce(summary)
    margin = s.outlier_margin if margin is None else margin
    mods = sorted(s.modules, key=lambda m: m.id)
    nb = np.array([[-1 if m.faces[face] is None else m.faces[face] for face in (1, 2, 3, 4)]
                   for m in mods], dtype=np.int64).reshape(-1, 4)
    init_dir = [m.initial.direction or 0 for m in mods]
    init_conf = [math.nan if m.initial.confidence is None else m.initial.confidence for m in mods]
    expected = expected_directions(init_dir, init_conf, nb, margin)
    final_dirs = {m.final.direction for m in mods}
    problems = []
    agreed = len(final_dirs) == 1 and None not in final_dirs
    if not agreed:
        problems.append(f"no agreement: final directions {sorted(final_dirs, key=str)}")
    if s.agreed != agreed:
        problems.append(f"summary says agreed={s.agreed} but modules hold {sorted(final_dirs, key=str)}")
    direction_ok = agreed and final_dirs <= expected
    if agreed and not direction_ok:
        problems.append(f"agreed on {final_dirs.pop()} but the highest non-outlier reading "
                        f"points {sorted(expected)}")
    ratio, phase_ok = None, False
    if agreed and all(m.initial.phase is not None for m in mods):
        offsets = np.repeat(desired_offsets(mods[0].final.direction), len(mods), axis=0)
        e0 = float(phase_error([m.initial.phase for m in mods], nb, offsets))
        e1 = float(phase_error([m.final.phase for m in mods], nb, offsets))
        ratio = e1 / e0 if e0 > 0 else 0.0
        phase_ok = ratio < TARGET_RATIO
        if not phase_ok:
            problems.append(f"phase offsets not satisfied: ε/ε(0) = {ratio:.3f} ≥ {TARGET_RATIO}")
    elif agreed:
        problems.append("summary lacks initial phases: cannot judge phase offsets")
    return Conformance(agreed, expected, direction_ok, ratio, phase_ok, problems)
