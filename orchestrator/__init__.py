"""amorph orchestrator: the CLI, the in-process batch engine, experiments.

The orchestrator launches, observes and injects; it never decides anything for a module.
"""
