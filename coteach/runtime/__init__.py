"""Task-agnostic co-teaching runtime: schedules, topology, sampler, checkpoints, local and
distributed runtimes. Nothing here imports a task package (enforced by tests/runtime/test_boundary.py).
"""
