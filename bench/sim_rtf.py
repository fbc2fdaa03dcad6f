"""Benchmark: the bridge's real-time factor with live module processes (see
orchestrator/benchmarks/sim.py).

    .venv/bin/python -m bench.sim_rtf [--sizes 1,4,16,64] [--cycles 1] [--repeats 3] [--pipelined]
"""
from orchestrator.benchmarks.sim import main

if __name__ == "__main__":
    main()
