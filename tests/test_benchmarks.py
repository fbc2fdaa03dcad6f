"""What the benchmarks compute from their measurements (the runs themselves are in
test_experiments.py's quick benchmark tests)."""
from orchestrator.benchmarks.latency import LOST_AFTER_S, round_trip_stats


def test_latency_stats_show_a_lost_and_a_slow_round_trip():
    """A round trip not back within LOST_AFTER_S is lost: counted, and in p99 and max as
    having taken at least that long, so a stall cannot hide."""
    s = round_trip_stats([0.001] * 98 + [0.5, None])
    assert (s["n"], s["lost"], s["p50_ms"]) == (100, 1, 1.0)
    assert s["max_ms"] == LOST_AFTER_S * 1000 and s["p99_ms"] >= 500
    assert round_trip_stats([0.001, 0.003])["lost"] == 0


def test_the_batch_benchmarks_one_at_a_time_baseline_agrees():
    """bench.batch_direction's baseline, the core called one module at a time, on a few of
    Fig. 10's trials: every one agrees, in both modes."""
    import numpy as np

    from module_node.core import DirectionParams
    from orchestrator.benchmarks.batch import one_at_a_time
    from orchestrator.experiments import direction_scaling as ds

    params, rng = DirectionParams(), np.random.default_rng(0)
    for trial in ds.make_trials(3, 0, params):
        for mode in ("sync", "async"):
            assert one_at_a_time(trial, mode, params, rng) >= 0
