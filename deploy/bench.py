"""Benchmarks: commands that print figures (never thresholds in tests).

``amsitl bench model`` times, from Python, the model queries the controller
makes each control step and prints the median and p99 microseconds per call.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from controller.gains_file import load_gains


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
    from bridge.robot_description import RobotDescription
    from controller.model import RobotModel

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


def bench_controller(*, steps: int = 2000) -> list[tuple[str, np.ndarray]]:
    """Time one control step (set_state, set_reference, update) of each law along the helix.

    Each state is the law's own previous reference xi_r, dxi_r with measurement-sized
    noise (1e-3, 1e-2) and the references are the helix's: every branch of the step
    (CLIK, bottom layer, allocation, adaptation) runs, with tracking errors of flight's
    size: the model-based laws saturate the allocation in about one step of ten (in
    flight one of two hundred; a state held at the hover while the helix moves on
    would make it two of three), the PID in six of ten (flight: seven).
    """
    from bridge.robot_description import RobotDescription
    from controller.laws import LAW_NAMES, make_law
    from controller.model import RobotModel
    from deploy.scenario import case_study_helix

    robot = RobotModel(RobotDescription.load())
    config = load_gains()
    xi0 = robot.desc.initial_xi()
    traj = case_study_helix(robot)
    rng = np.random.default_rng(0)
    dt = config.dt_s
    rows = []
    for name in LAW_NAMES:
        law = make_law(name, robot=robot, config=config)
        law.reset(xi0)
        k = 0
        xi, xi_dot = xi0, np.zeros(12)

        def step(law=law):
            nonlocal k, xi, xi_dot
            law.set_state(
                xi + rng.normal(scale=1e-3, size=12), xi_dot + rng.normal(scale=1e-2, size=12)
            )
            law.set_reference(traj.at(k * dt))
            law.update(dt)
            xi, xi_dot = law.output.xi_r, law.output.xi_r_dot
            k += 1

        rows.append((f"{name} control step", time_call(step, calls=steps)))
    print_table(rows)
    return rows


def bench_scenario(*, duration_s: float = 60.0) -> dict[str, float]:
    """Real-time factor of the in-process case study per law, with MuJoCo alone as the floor."""
    from bridge.robot_description import RobotDescription
    from controller.laws import LAW_NAMES
    from deploy.scenario import Scenario, run_in_process
    from plant.physics import Plant

    plant = Plant(RobotDescription.load())
    hover = plant.model.key("hover").ctrl
    t0 = time.perf_counter()
    for _ in range(round(duration_s)):  # open-loop hover is unstable: restart it every second
        plant.reset()
        plant.set_controls(hover[:8], hover[8:])
        for _ in range(200):
            plant.step(5)
    floor = time.perf_counter() - t0
    print(f"{'run':<24}  {'wall_s':>7}  {'sim/wall':>8}")
    print(f"{'MuJoCo plant alone':<24}  {floor:7.2f}  {duration_s / floor:8.1f}")
    rtf = {}
    for name in LAW_NAMES:
        t0 = time.perf_counter()
        run_in_process(name, Scenario(seed=0, duration_s=duration_s))
        wall = time.perf_counter() - t0
        rtf[name] = duration_s / wall
        print(f"{name + ' (in-process)':<24}  {wall:7.2f}  {rtf[name]:8.1f}")
    return rtf


def _integrator_run(args: tuple[str, int, str, float | None]) -> tuple[tuple[str, int, str], dict]:
    from deploy.scenario import Scenario, metrics, run_in_process

    law, seed, integrator, duration_s = args
    m = metrics(
        run_in_process(law, Scenario(seed=seed, duration_s=duration_s, integrator=integrator))
    )
    return (law, seed, integrator), m


def bench_integrators(
    *,
    integrators: tuple[str, ...] = ("RK4", "implicit"),
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4),
    duration_s: float | None = None,
    jobs: int = 1,
) -> dict:
    """The reproduction's figures (every law, ``seeds``) under each integrator, side by side.

    Prints a markdown table: per law and seed, the end-effector error peak after
    20 s and its RMS [cm] for each integrator, and the largest relative
    difference from the first integrator [%] (docs/assumptions.md, "Integrator").
    Then the plant's cost: microseconds of `plant.physics.Plant.step` per
    simulated millisecond for each integrator, measured interleaved in this run.
    """
    from concurrent.futures import ProcessPoolExecutor

    from bridge.robot_description import RobotDescription
    from controller.laws import LAW_NAMES
    from plant.physics import Plant

    work = [(law, s, i, duration_s) for law in LAW_NAMES for s in seeds for i in integrators]
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            results = dict(pool.map(_integrator_run, work))
    else:
        results = dict(map(_integrator_run, work))
    ref = integrators[0]
    keys = (("ee_pos_err_peak_after_20s_m", "peak"), ("ee_pos_err_rms_m", "RMS"))
    head = " | ".join(f"{label} {i} [cm]" for _, label in keys for i in integrators)
    print(f"| law | seed | {head} | max diff vs {ref} [%] |")
    print("|---|---|" + "---|" * (len(keys) * len(integrators) + 1))
    worst = 0.0
    for law in LAW_NAMES:
        for s in seeds:
            ms = {i: results[(law, s, i)] for i in integrators}
            lost = [i for i, m in ms.items() if m["outcome"]["kind"] != "ok"]
            cells, diff = [], 0.0
            for key, _ in keys:
                for i in integrators:
                    v = ms[i][key]
                    cells.append("n/a" if v is None else f"{100 * v:.3f}")
                    if v is not None and ms[ref][key]:
                        diff = max(diff, abs(v / ms[ref][key] - 1.0))
            worst = max(worst, diff)
            note = f" (diverged: {', '.join(lost)})" if lost else ""
            print(f"| {law} | {s} | {' | '.join(cells)} | {100 * diff:.2f}{note} |")
    print(f"largest relative difference: {100 * worst:.2f} %")
    cost = step_cost_us_per_ms(
        integrators=integrators, plant_factory=Plant, desc=RobotDescription.load()
    )
    for i in integrators:
        print(f"plant step, {i}: {cost[i]:.1f} us per simulated ms (median of interleaved runs)")
    return {"results": results, "max_rel_diff": worst, "step_cost_us_per_ms": cost}


def step_cost_us_per_ms(
    *, integrators: tuple[str, ...], plant_factory, desc, seconds: int = 2, rounds: int = 5
) -> dict[str, float]:
    """Wall microseconds of ``Plant.step`` per simulated ms, hovering open loop with eq. (74).

    The integrators take turns, ``rounds`` times, ``seconds`` simulated seconds
    each (restarted every second: open-loop hover is unstable), so machine load
    hits them alike; the median per integrator.
    """
    plants = {i: plant_factory(desc, integrator=i) for i in integrators}
    times: dict[str, list[float]] = {i: [] for i in integrators}
    for _ in range(rounds):
        for i, plant in plants.items():
            hover = plant.model.key("hover").ctrl
            wall = 0.0
            for _ in range(seconds):
                plant.reset()
                plant.set_controls(hover[:8], hover[8:])
                t0 = time.perf_counter()
                plant.step(1000)
                wall += time.perf_counter() - t0
            times[i].append(wall / (seconds * 1000) * 1e6)
    return {i: float(np.median(t)) for i, t in times.items()}
