"""One codec for a module's config: every field of ProtocolConfig (its direction rule's
params and its sensor faults included) survives the module's command line and the run
message, with non-default values; a setting the codec does not know is refused."""
from __future__ import annotations

import dataclasses
import typing

import pytest
from hypothesis import given, strategies as st

from module_node.core import DirectionParams
from module_node.core.rules import RULES
from module_node.faults import SensorFault
from module_node.link import LinkFaults
from module_node.node import NodeConfig
from module_node.protocol import ProtocolConfig
from module_node.transport import ZenohOptions

DEFAULT = ProtocolConfig(module=0)


def _params_class(rule: str) -> type:
    return type(RULES[rule].params(DEFAULT.params))


def sensor_faults(module: int):
    """A module's own sensor faults, each kind with values that need all their digits."""
    finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
    one = st.one_of(
        st.builds(SensorFault, st.just(module), st.just("stuck"), finite, st.none() | st.integers(1, 4)),
        st.builds(SensorFault, st.just(module), st.just("noise"), st.floats(0.0, 10.0)),
        st.builds(SensorFault, st.just(module), st.sampled_from(("nan", "clear"))))
    return st.lists(one, min_size=1, max_size=4).map(tuple)


def value_of(hint, default, name: str):
    """Values of a field's type other than its default, derived from the type alone (so a
    field added later is drawn too), within what every field of that type accepts."""
    args = typing.get_args(hint)
    if type(None) in args:  # X | None: an X (the default None is what is left out)
        (inner,) = [a for a in args if a is not type(None)]
        s = value_of(inner, None, name)
        return s if default is None else (s | st.none()).filter(lambda v: v != default)
    if hint is bool:
        return st.just(not default)
    if hint is int:
        hi = 2**63 - 1 if name == "seed" else 10_000
        return st.integers(1, hi).filter(lambda v: v != default)
    if hint is float:
        # (0, 1): what every float setting accepts (gains, shares, seconds, readings)
        return st.floats(0.0, 1.0, exclude_min=True, exclude_max=True).filter(lambda v: v != default)
    raise TypeError(f"{name}: no strategy for {hint!r}")


def config_strategy(direction: str | None = None):
    """A ProtocolConfig with every field away from its default (``direction`` fixed, if
    given: the params are then that rule's)."""
    hints = typing.get_type_hints(ProtocolConfig)

    @st.composite
    def build(draw):
        kw = {}
        module = draw(st.integers(0, 1_000_000))
        rule = direction or draw(st.sampled_from([r for r in RULES if r != DEFAULT.direction]))
        for f in dataclasses.fields(ProtocolConfig):
            d = getattr(DEFAULT, f.name)
            if f.name == "module":
                kw[f.name] = module
            elif f.name == "direction":
                kw[f.name] = rule
            elif f.name == "faults":
                kw[f.name] = draw(sensor_faults(module))
            elif f.name == "params":
                cls = _params_class(rule)
                ph = typing.get_type_hints(cls)
                pd = cls()
                kw[f.name] = cls(**{p.name: draw(value_of(ph[p.name], getattr(pd, p.name), p.name))
                                    for p in dataclasses.fields(cls)})
            elif hints[f.name] is str:  # a choice field names its choices
                kw[f.name] = draw(st.sampled_from([c for c in f.metadata["choices"] if c != d]))
            else:
                kw[f.name] = draw(value_of(hints[f.name], d, f.name))
        return ProtocolConfig(**kw)

    return build()


def node(proto: ProtocolConfig) -> NodeConfig:
    return NodeConfig("r1", ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7447",), lease_ms=500),
                      proto, faces=(3, -1, 4, -1), link=LinkFaults(0.1, 0.02, 0.2))


def every_field_differs(cfg: ProtocolConfig) -> None:
    for f in dataclasses.fields(ProtocolConfig):
        if f.name not in ("module", "params"):
            assert getattr(cfg, f.name) != getattr(DEFAULT, f.name), f.name


@given(config_strategy())
def test_the_command_line_carries_every_field(proto):
    from module_node.cli import build_parser, config_from_args, node_args

    every_field_differs(proto)
    cfg = node(proto)
    assert config_from_args(build_parser().parse_args(node_args(cfg))) == cfg


@pytest.mark.parametrize("rule", sorted(RULES))
@given(data=st.data())
def test_each_rules_params_cross_the_command_line(rule, data):
    from module_node.cli import build_parser, config_from_args, node_args

    cfg = node(data.draw(config_strategy(rule)))
    assert config_from_args(build_parser().parse_args(node_args(cfg))) == cfg


def other_faults(module: int):
    """Sensor faults of the robot's other modules, which a run message carries too."""
    return st.lists(st.builds(SensorFault, st.integers(0, 1_000_000).filter(lambda m: m != module),
                              st.just("stuck"), st.floats(0.0, 1.0), st.integers(1, 4)), max_size=3)


@given(config_strategy(), st.data())
def test_the_run_message_carries_every_field(proto, data):
    """Through RunMsg's bytes: the config a launcher on another host builds for a module is
    the one the orchestrator's own modules run."""
    from module_node.wire.config import run_settings
    from module_node.wire.messages import RunMsg

    every_field_differs(proto)
    faults = data.draw(other_faults(proto.module)) + list(proto.faults)
    template = dataclasses.replace(proto, module=0, faults=())
    run = RunMsg("#.#\n###", "u", run_settings(template, faults), 500)
    back = RunMsg.from_wire(run.to_wire())
    assert back == run
    assert back.config(proto.module) == proto


@pytest.mark.parametrize("rule", sorted(RULES))
@given(data=st.data())
def test_each_rules_params_cross_the_run_message(rule, data):
    from module_node.wire.config import run_settings
    from module_node.wire.messages import RunMsg

    proto = data.draw(config_strategy(rule))
    run = RunMsg("#", "single", run_settings(dataclasses.replace(proto, module=0, faults=()), proto.faults), 1000)
    assert RunMsg.from_wire(run.to_wire()).config(proto.module) == proto


def test_the_defaults_cross_both():
    from module_node.cli import build_parser, config_from_args, node_args
    from module_node.wire.config import run_settings
    from module_node.wire.messages import RunMsg

    cfg = node(ProtocolConfig(module=3))
    assert config_from_args(build_parser().parse_args(node_args(cfg))) == cfg
    assert RunMsg.from_wire(RunMsg("#", "single", run_settings(ProtocolConfig(module=0)), 1000).to_wire()).config(3) \
        == ProtocolConfig(module=3)


# ---- what is refused ------------------------------------------------------------------------

def module_main(*args):
    """``python -m module_node``'s main with these options: its exit code and stderr."""
    import contextlib
    import io

    from module_node.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exit_:
        main(["--robot", "r1", "--id", "2", *args])
    return exit_.value.code, err.getvalue()


@pytest.mark.parametrize("args, says", [
    (["--stale-limit=3"], "--stale-limit: not a setting of direction rule 'paper'"),
    (["--direction=adaptive", "--stale-limit=x"], "--stale-limit 'x': expected a whole number"),
    (["--jitter=nan"], "--jitter: expected a finite number"),
    (["--sensor-step=0"], "sensor_step must be a number > 0"),
    (["--neighbour-grace=-1"], "neighbour_grace must be a number of seconds ≥ 0"),
    (["--republish=inf"], "--republish: expected a finite number"),
    (["--under-hop-cap=70000"], "under_hop_cap must be a whole number in 1 … 65535"),
    (["--seed=9223372036854775808"], "seed must be a whole number 0 ≤ seed < 2^63"),
    (["--fault=kill:2@1"], "a module takes sensor faults only"),
    (["--fault=sensor:3:nan"], "is not for module 2"),
    (["--initial-phase=none", "--arrive-at=x"], "--arrive-at 'x': expected a number"),
    (["--no-such-setting=1"], "unrecognized arguments: --no-such-setting=1"),
])
def test_the_command_line_refuses_what_is_not_a_setting(args, says):
    code, err = module_main(*args)
    assert code == 2 and says in err, err


def run_bytes(**change) -> bytes:
    """A valid run message's bytes with fields changed (None: left out), for the refusals."""
    import msgpack

    from module_node.wire.config import run_settings
    from module_node.wire.messages import RunMsg

    body = msgpack.unpackb(RunMsg("#", "single", run_settings(ProtocolConfig(module=0, direction="adaptive")),
                                  1000).to_wire())
    for k, v in change.items():
        if k.startswith("settings."):
            body["settings"][k.split(".", 1)[1]] = v
        elif v is None:
            del body[k]
        else:
            body[k] = v
    return msgpack.packb(body, use_bin_type=True)


@pytest.mark.parametrize("change, says", [
    ({"settings.bogus": 1}, "'bogus': not a setting of a module"),
    ({"settings.jitter": "0.1"}, "jitter: expected a finite number"),
    ({"settings.stale_limit": 2.0}, "stale_limit: expected a whole number"),
    ({"settings.clocked": 1}, "clocked: expected true or false"),
    ({"settings.mode": "sync"}, "['mode'] are fields of the message"),
    ({"settings.module": 3}, "'module'"),
    ({"direction": "paper"}, "stale_limit: not a setting of direction rule 'paper'"),
    ({"mode": "sometimes"}, "mode: expected one of sync, async"),
    ({"seed": 2**63}, "seed must be a whole number 0 ≤ seed < 2^63"),
    ({"faults": ["sensor:1:wobble"]}, "unknown sensor fault 'wobble'"),
    ({"settings": [1]}, "settings: expected a map"),
    ({"period": None}, "missing ['period']"),
])
def test_the_run_message_refuses_what_is_not_a_setting(change, says):
    from module_node.wire.messages import RunMsg, WireError

    with pytest.raises(WireError) as exc:
        RunMsg.from_wire(run_bytes(**change))
    assert says in str(exc.value)


def test_an_old_run_message_without_settings_still_reads():
    """A schema-2 run message as it was before ``settings``: the module defaults fill in."""
    from module_node.wire.messages import RunMsg

    run = RunMsg.from_wire(run_bytes(settings=None, direction=None, phase_rule=None,
                                     outlier_margin=0.3))
    assert run.config(1) == ProtocolConfig(module=1, params=DirectionParams(outlier_margin=0.3))


# ---- settings the protocol follows ----------------------------------------------------------

def test_the_arrival_band_follows_the_modules_sensor_step():
    """Resting at the light ends once the held reading falls two steps of the module's own
    sensor grid below arrive_at: 0.2 with sensor_step 0.1 (it was 0.1 whatever the step)."""
    from module_node.protocol import ARRIVE_BAND_STEPS, rests

    assert ARRIVE_BAND_STEPS == 2
    assert rests(True, 0.85, 1.0, 0.1) and not rests(True, 0.8, 1.0, 0.1)
    assert rests(True, 0.95, 1.0, 0.05) and not rests(True, 0.9, 1.0, 0.05)
    assert not rests(False, 0.95, 1.0, 0.1)


def test_the_hop_cap_is_the_modules_setting():
    from module_node.protocol import under_hops

    assert under_hops(False, [9], cap=10) == 10 and under_hops(False, [10], cap=10) == -1


def resting_seen(sensor_step: float) -> list[bool]:
    """A clocked module (adaptive rule, arrive_at 1.0) whose own east reading, the robot's
    best, goes 0.9, 1.0, 0.9, 0.8: whether it rests at each control step."""
    from module_node.protocol import ModuleProtocol
    from module_node.wire.messages import ActMsg, ClockMsg, FacesMsg, SenseMsg, StateMsg

    p = ModuleProtocol(ProtocolConfig(module=1, clocked=True, arrive_at=1.0, sensor_step=sensor_step,
                                      direction="adaptive", phases="synchronized"), now=0.0)
    p.receive("faces", FacesMsg(1, (2, 0, -1, -1)).to_wire(), 0.0)
    for n in (0, 2):
        p.liveliness(n, True, 0.0)
    seen = []
    for k, conf in enumerate([0.9, 1.0, 0.9, 0.8]):
        t = 0.2 * k
        p.receive("sense", SenseMsg(1, (conf, 0.1, 0.1, 0.1)).to_wire(), t)
        for n in (0, 2):  # the neighbours' round for this step's barrier: dimmer, no outlier
            p.receive("state", StateMsg(n, p.seq, 3, 0.5, 0.0, 0.8, 0.0, heading=3).to_wire(), t, sender=n)
        p.receive("clock", ClockMsg(4 * k, t, 4, 0.05).to_wire(), t)
        p.advance(t)
        (act,) = [ActMsg.from_wire(o.payload) for o in p.take() if getattr(o, "topic", None) == "act"]
        seen.append(act.resting)
    return seen


def test_a_clocked_module_keeps_resting_within_two_of_its_own_steps():
    """Through the protocol: with sensor_step 0.1 a module that rests at 1.0 still rests at
    0.9, one of its steps below; with the default 0.05 that is two steps and it walks."""
    assert resting_seen(0.1) == [False, True, True, False]
    assert resting_seen(0.05) == [False, True, False, False]


def under_seen(cap: int, heard: int) -> list[tuple[bool, int]]:
    """A clocked module (arrival "under", ``under_hop_cap`` ``cap``) reading 0.95 east, whose
    neighbours report ``heard`` hops to a module the light is under: (rests, its own hops)
    at each of three control steps."""
    from module_node.protocol import ModuleProtocol
    from module_node.wire.messages import ActMsg, ClockMsg, FacesMsg, SenseMsg, StateMsg

    p = ModuleProtocol(ProtocolConfig(module=1, clocked=True, arrive_at=1.0, arrival="under", under_hop_cap=cap,
                                      direction="adaptive", phases="synchronized"), now=0.0)
    p.receive("faces", FacesMsg(1, (2, 0, -1, -1)).to_wire(), 0.0)
    for n in (0, 2):
        p.liveliness(n, True, 0.0)
    seen = []
    for k in range(3):
        t = 0.2 * k
        p.receive("sense", SenseMsg(1, (0.95, 0.3, 0.3, 0.3)).to_wire(), t)
        for n in (0, 2):
            p.receive("state", StateMsg(n, p.seq, 3, 0.5, 0.0, 0.8, 0.0, heading=3, under=heard).to_wire(),
                      t, sender=n)
        p.receive("clock", ClockMsg(4 * k, t, 4, 0.05).to_wire(), t)
        p.advance(t)
        (act,) = [ActMsg.from_wire(o.payload) for o in p.take() if getattr(o, "topic", None) == "act"]
        seen.append((act.resting, p.under))
    return seen


def test_a_module_follows_its_own_hop_cap():
    """Neighbours 3 hops from the light: within reach of the default cap (64), past a cap of 3."""
    assert under_seen(64, 3)[1:] == [(True, 4), (True, 4)]
    assert under_seen(3, 2)[1:] == [(True, 3), (True, 3)]
    assert under_seen(3, 3) == [(False, -1)] * 3
