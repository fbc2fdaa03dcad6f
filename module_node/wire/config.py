"""One codec for a module's :class:`~module_node.protocol.ProtocolConfig`: the module's
command line (``python -m module_node``) and the run message (:class:`RunMsg`) both go
through it, so what a module is told is what it runs, whichever way it was told.

A config is a flat set of *settings*, one per field of ``ProtocolConfig``, with the fields
of its direction rule's params (``outlier_margin``, ``stale_limit``, …) in place of
``params``. Everything is derived from the dataclass fields and their types, so a field
added to ``ProtocolConfig`` (of type int, float, str, bool, ``X | None``, or the sensor
faults) crosses both with no change here. A choice field lists its choices in its
``metadata["choices"]``.

* :func:`encode` / :func:`decode`: a config as plain values (msgpack and JSON types) by
  setting name; :func:`decode` refuses an unknown setting, a setting of another direction
  rule, a value of the wrong type and a config ``ProtocolConfig`` refuses, with a
  :class:`SettingError` naming the setting.
* :func:`run_settings`, :func:`run_config`: a run's settings as a ``RunMsg`` carries them
  (every module's faults, no module id), and one module's config from them.
* :func:`to_argv`, :func:`add_options`, :func:`from_options`: the same as command-line
  options, ``--NAME=VALUE`` (``module`` is ``--id``, each sensor fault a ``--fault``).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache

from module_node.core.rules import RULES
from module_node.faults import FaultSpecError, SensorFault, parse_fault
from module_node.protocol import ProtocolConfig, params_class


class SettingError(ValueError):
    """A setting that cannot be decoded; the message names it as its carrier spells it."""


#: How the command line spells a setting where it is not ``--`` + its name with dashes.
OPTION_NAMES = {"module": "id", "faults": "fault"}
_FAULTS = tuple[SensorFault, ...]


@dataclass(frozen=True)
class Setting:
    name: str
    kind: type  # int, float, str, bool, or _FAULTS
    optional: bool  # None is a value
    choices: tuple[str, ...] | None
    owner: type  # ProtocolConfig, or the params class it is a field of
    required: bool  # no default (the module id)

    @property
    def option(self) -> str:
        return "--" + OPTION_NAMES.get(self.name, self.name).lower().replace("_", "-")


def _kind(name: str, hint) -> tuple[type, bool]:
    args = typing.get_args(hint)
    optional = type(None) in args
    if optional:
        (hint,) = [a for a in args if a is not type(None)]
    if hint in (int, float, str, bool) or hint == _FAULTS:
        return hint, optional
    raise TypeError(f"ProtocolConfig.{name}: the config codec has no encoding for {hint!r}")


def _settings_of(cls: type) -> list[Setting]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if cls is ProtocolConfig and f.name == "params":  # stands for the params' own fields
            out.append(Setting("params", object, False, None, cls, False))
            continue
        kind, optional = _kind(f.name, hints[f.name])
        out.append(Setting(f.name, kind, optional, f.metadata.get("choices"), cls, required))
    return out


@cache
def _params_classes() -> dict[str, type]:
    return {rule: params_class(rule) for rule in RULES}


@cache
def settings() -> tuple[Setting, ...]:
    """Every setting: ProtocolConfig's fields, and in place of ``params`` the fields of every
    direction rule's params class (each once)."""
    out: list[Setting] = []
    for s in _settings_of(ProtocolConfig):
        if s.name != "params":
            out.append(s)
            continue
        seen = set()
        for cls in _params_classes().values():
            for p in _settings_of(cls):
                if p.name not in seen:
                    seen.add(p.name)
                    out.append(p)
    names = [s.name for s in out]
    clash = {n for n in names if names.count(n) > 1}
    if clash:
        raise TypeError(f"a params field has the name of a ProtocolConfig field: {sorted(clash)}")
    return tuple(out)


@cache
def _by_name() -> dict[str, Setting]:
    return {s.name: s for s in settings()}


# ---- plain values -------------------------------------------------------------------------

def _plain(s: Setting, v):
    if s.kind == _FAULTS:
        return [f.spec() for f in v]
    if v is None or s.kind in (bool, str):
        return v
    return s.kind(v)  # a numpy number, or an int given for a float, as the plain type


def encode(cfg: ProtocolConfig) -> dict:
    """``cfg`` as plain values by setting name, in declaration order: the faults as their
    spec strings, the params as their own fields."""
    out = {}
    for f in dataclasses.fields(ProtocolConfig):
        if f.name == "params":
            for p in dataclasses.fields(cfg.params):
                out[p.name] = _plain(_by_name()[p.name], getattr(cfg.params, p.name))
        else:
            out[f.name] = _plain(_by_name()[f.name], getattr(cfg, f.name))
    return out


def _value(s: Setting, v, spell):
    """A plain value of setting ``s`` checked for its type (what msgpack and JSON give)."""
    where = spell(s)
    if v is None:
        if s.optional:
            return None
        raise SettingError(f"{where}: a value is required")
    if s.kind is bool:
        if type(v) is not bool:
            raise SettingError(f"{where}: expected true or false, got {v!r}")
        return v
    if s.kind is int:
        if type(v) is not int:
            raise SettingError(f"{where}: expected a whole number, got {v!r}")
        return v
    if s.kind is float:
        if type(v) not in (int, float) or not math.isfinite(v):
            raise SettingError(f"{where}: expected a finite number, got {v!r}")
        return float(v)
    if s.kind is str:
        if type(v) is not str:
            raise SettingError(f"{where}: expected a string, got {v!r}")
        if s.choices is not None and v not in s.choices:
            raise SettingError(f"{where}: expected one of {', '.join(s.choices)}, got {v!r}")
        return v
    # the sensor faults: a list of spec strings
    if not isinstance(v, (list, tuple)) or not all(type(x) is str for x in v):
        raise SettingError(f"{where}: expected a list of sensor fault specs, got {v!r}")
    out = []
    for spec in v:
        try:
            f = parse_fault(spec)
        except FaultSpecError as exc:
            raise SettingError(f"{where}: {exc}") from None
        if not isinstance(f, SensorFault):
            raise SettingError(f"{where} {spec!r}: a module takes sensor faults only")
        out.append(f)
    return tuple(out)


def _name(s: Setting) -> str:
    return s.name


def decode(values: Mapping, spell=_name) -> ProtocolConfig:
    """The config ``values`` (plain values by setting name, as :func:`encode` gives them)
    describe; a setting left out takes its default. Raises :class:`SettingError`, naming
    the setting as ``spell(setting)`` gives it."""
    known = _by_name()
    for name in values:
        if name not in known or name == "params":
            raise SettingError(f"{name!r}: not a setting of a module (the settings are "
                               f"{', '.join(s.name for s in settings())})")
    kw = {name: _value(known[name], v, spell) for name, v in values.items()}
    rule = kw.get("direction", _default_of("direction"))
    cls = _params_classes()[rule]
    own = {f.name for f in dataclasses.fields(cls)}
    params = {}
    for name in list(kw):
        s = known[name]
        if s.owner is ProtocolConfig:
            continue
        if name not in own:
            raise SettingError(f"{spell(s)}: not a setting of direction rule {rule!r}")
        params[name] = kw.pop(name)
    try:
        kw["params"] = cls(**params)
        return ProtocolConfig(**kw)
    except TypeError as exc:  # a required setting left out
        missing = [spell(s) for s in settings() if s.required and s.name not in kw]
        raise SettingError(f"{', '.join(missing) or 'config'}: required ({exc})") from None
    except ValueError as exc:
        raise SettingError(str(exc)) from None


@cache
def _defaults() -> dict:
    out = encode(ProtocolConfig(module=0))
    for cls in _params_classes().values():
        out.update({k: v for k, v in dataclasses.asdict(cls()).items() if k not in out})
    return out


def _default_of(name: str):
    return _defaults()[name]


# ---- the run message ----------------------------------------------------------------------

def run_settings(template: ProtocolConfig, faults=()) -> dict:
    """What every module of a run is told, for :class:`~module_node.wire.messages.RunMsg`:
    ``template``'s settings but ``module``, and ``faults`` the sensor faults of every
    module (each module keeps its own)."""
    values = encode(template)
    del values["module"]
    values["faults"] = [f.spec() for f in faults]
    return values


def run_config(values: Mapping, module: int) -> ProtocolConfig:
    """Module ``module``'s config from a run's settings (:func:`run_settings`): its id and
    its own sensor faults. Every fault is checked, not only the module's. Raises
    :class:`SettingError`."""
    values = dict(values)
    if "module" in values:
        raise SettingError("'module': a run's settings are every module's; the id is not one of them")
    faults = _value(_by_name()["faults"], values.pop("faults", []), _name)
    values["faults"] = [f.spec() for f in faults if f.module == module]
    return decode({**values, "module": module})


# ---- the command line ---------------------------------------------------------------------

_NONE = "none"


def _text(s: Setting, v) -> str:
    if v is None:
        return _NONE
    if s.kind is float:
        return repr(float(v))  # the shortest text that reads back as the same float
    return str(v)


def to_argv(cfg: ProtocolConfig) -> list[str]:
    """Options that make the module's command line give back ``cfg`` (every setting, in
    ``--NAME=VALUE`` form so that a value such as ``-1.5`` is never taken for an option)."""
    out = []
    for name, v in encode(cfg).items():
        s = _by_name()[name]
        if s.kind == _FAULTS:
            out += [f"{s.option}={spec}" for spec in v]
        elif s.kind is bool:
            out.append(s.option if v else "--no-" + s.option[2:])
        else:
            out.append(f"{s.option}={_text(s, v)}")
    return out


#: What each setting is, for ``--help`` (a setting missing here still works; its help
#: then only names it).
HELP = {
    "module": "this module's id",
    "mode": "sync: a local barrier per round; async: each module on its own timer",
    "period": "seconds between rounds (sync: at least; async: the mean)",
    "jitter": "async: the relative spread of the period, in [0, 1)",
    "seed": "random draws, 0 ≤ seed < 2^63",
    "alpha": "phase gain α of Alg. 1, 0 < α ≤ 1",
    "direction": "the direction rule: the paper's, or the adaptive one",
    "phase_rule": "the phase rule: Alg. 1 (paper), or Alg. 1 with learned momentum (accelerated)",
    "outlier_margin": "how much higher a reading must be to be an outlier (§IV-B)",
    "tie_noise": "standard deviation of the tie-break draw",
    "stale_limit": "K: updates without news before a held copy expires",
    "max_age": "hops and updates after which a value is too old",
    "hold": "H: updates a new direction must last before the heading follows",
    "band": "reading hysteresis: a change this large is offered at once (0: off)",
    "dwell": "reading hysteresis: a smaller change once it has lasted this many updates",
    "phases": "coordinated: Alg. 1 from a random start; synchronized: all 0; random: fixed random",
    "gait": "paper: one phase, offsets of the direction walked; heading: two phase fields with fixed "
            "offsets, walking toward the light's bearing",
    "initial_phase": "a fixed start phase",
    "faults": "sensor fault spec at start (repeatable)",
    "sensor_step": "the step of the sensor grid readings are rounded to",
    "neighbour_grace": "seconds a face-neighbour never seen alive counts as present",
    "republish": "seconds after which a state not sent is sent again (clocked: while it waits)",
    "clocked": "follow the sim clock: a round every --round-steps control steps, setpoints for every tick",
    "round_steps": "clocked: control steps between rounds (async: the mean)",
    "gait_L": "maximal actuator extension L (m)",
    "cycle_seconds": "gait period 2π/ω (s)",
    "arrive_at": "clocked: rest (actuators retracted) once the robot's best reading reaches this",
    "arrival": "near: rest at --arrive-at; under: rest once the light is under one of the robot's modules",
    "under_hop_cap": "arrival under: a hop count past this is none (how far out a robot rests)",
}


def _help(s: Setting) -> str:
    what = HELP.get(s.name, s.name)
    if s.owner is not ProtocolConfig:
        rules = [r for r, cls in _params_classes().items() if s.name in {f.name for f in dataclasses.fields(cls)}]
        if len(rules) < len(_params_classes()):
            what = f"{' and '.join(rules)} rule: {what}"
    if s.required or s.kind == _FAULTS:
        return what
    d = _default_of(s.name)
    default = _NONE if d is None else (str(d).lower() if s.kind is bool else _text(s, d))
    return f"{what} (default {default})"


def add_options(parser: argparse.ArgumentParser) -> None:
    """One option per setting; a value is read as text and decoded by :func:`from_options`
    (an option left out is absent from the namespace, and takes the module's default)."""
    group = parser.add_argument_group("module settings (ProtocolConfig)")
    for s in settings():
        kw = dict(dest=f"setting_{s.name}", help=_help(s), default=argparse.SUPPRESS)
        if s.required:
            kw.update(required=True, default=None)
        if s.kind is bool:
            group.add_argument(s.option, action=argparse.BooleanOptionalAction, **kw)
        elif s.kind == _FAULTS:
            group.add_argument(s.option, action="append", metavar="SPEC", **kw)
        else:
            if s.choices is not None:
                kw["choices"] = s.choices + ((_NONE,) if s.optional else ())
            group.add_argument(s.option, metavar=None if s.choices else "VALUE", **kw)


def _read(s: Setting, text: str):
    if s.optional and text == _NONE:
        return None
    if s.kind is int:
        try:
            return int(text)
        except ValueError:
            raise SettingError(f"{s.option} {text!r}: expected a whole number") from None
    if s.kind is float:
        try:
            return float(text)
        except ValueError:
            raise SettingError(f"{s.option} {text!r}: expected a number") from None
    return text


def from_options(namespace: argparse.Namespace) -> ProtocolConfig:
    """The config the options of :func:`add_options` give. Raises :class:`SettingError`
    naming the option."""
    values = {}
    for s in settings():
        if not hasattr(namespace, f"setting_{s.name}"):
            continue
        v = getattr(namespace, f"setting_{s.name}")
        if s.kind is bool or s.kind == _FAULTS:
            values[s.name] = v
        else:
            values[s.name] = _read(s, v)
    return decode(values, spell=lambda s: s.option)


__all__ = ["SettingError", "Setting", "settings", "encode", "decode", "run_settings", "run_config",
           "to_argv", "add_options", "from_options"]
