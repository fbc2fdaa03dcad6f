"""Benchmark: 5000 direction-consensus trials in both modes with the batch engine, against the
same core called one module at a time (see orchestrator/benchmarks/batch.py).

    .venv/bin/python -m bench.batch_direction [--trials 5000] [--repeats 3] [--baseline-trials 40]
"""
from orchestrator.benchmarks.batch import main

if __name__ == "__main__":
    main()
