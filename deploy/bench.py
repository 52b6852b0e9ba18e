"""Benchmarks: commands that print figures (never thresholds in tests).

``amsitl bench model`` times, from Python, the model queries the controller
makes each control step and prints the median and p99 microseconds per call.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def time_call(fn: Callable[[], object], *, calls: int = 2000, warmup: int = 200) -> np.ndarray:
    """Per-call wall times [us] of ``fn`` over ``calls`` calls (after a warm-up)."""
    for _ in range(warmup):
        fn()
    out = np.empty(calls)
    clock = time.perf_counter_ns
    for i in range(calls):
        t0 = clock()
        fn()
        out[i] = (clock() - t0) * 1e-3
    return out


def print_table(rows: list[tuple[str, np.ndarray]]) -> None:
    """Print ``name  median  p99`` for each timing row."""
    width = max(len(name) for name, _ in rows)
    print(f"{'call':<{width}}  {'median_us':>10}  {'p99_us':>8}")
    for name, t in rows:
        print(f"{name:<{width}}  {np.median(t):10.1f}  {np.percentile(t, 99):8.1f}")


def bench_model(*, calls: int = 5000) -> list[tuple[str, np.ndarray]]:
    """Time M, C dxi, g, the end-effector kinematics and the controller's whole set."""
    from controller.model import RobotModel
    from plant.description import RobotDescription

    robot = RobotModel(RobotDescription.load())
    rng = np.random.default_rng(0)
    xi = robot.desc.initial_xi() + rng.normal(scale=0.1, size=12)
    xi_dot = rng.normal(scale=0.5, size=12)
    rows = [
        ("M(xi)", time_call(lambda: robot.mass_matrix(xi), calls=calls)),
        ("C(xi,dxi) dxi", time_call(lambda: robot.coriolis(xi, xi_dot), calls=calls)),
        ("g(xi)", time_call(lambda: robot.gravity(xi), calls=calls)),
        ("ee pose", time_call(lambda: robot.end_effector_pose(xi), calls=calls)),
        (
            "kinematics+Jacobians+dJ (terms, no C)",
            time_call(lambda: robot.terms(xi, xi_dot, with_coriolis=False), calls=calls),
        ),
        ("whole set (terms, with C)", time_call(lambda: robot.terms(xi, xi_dot), calls=calls)),
    ]
    print_table(rows)
    return rows
