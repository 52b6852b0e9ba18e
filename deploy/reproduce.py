"""`amsitl reproduce`: the paper's case study (Sec. 6) for the three laws, figures and numbers.

Runs the adaptive law, the same law without adaptation and the PID on the same
scenario and noise seed (in-process, deterministic), and writes into the output
directory the PNG equivalents of Figs. 3-8, ``results.json`` and ``results.md``
with the paper's reported figures beside ours and the issue's acceptance checks.
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from controller.laws import LAW_NAMES
from deploy.run_config import RunConfig
from deploy.scenario import Scenario, metrics, run_in_process

# What the paper reports (Sec. 6, Figs. 4 and 8); None where it gives no number.
PAPER = {
    "adaptive": {"ee_pos_err_peak_after_20s_m": 0.01},
    "model_based": {"ee_pos_err_peak_after_20s_m": None},
    "pid": {"ee_pos_err_peak_after_20s_m": 0.04},
    "disturbance_peak_n": {"x": 5.8, "y": 5.8, "z": 1.6},
}
ADAPTIVE_PEAK_BOUND_M = 0.015  # the issue's acceptance bound on the adaptive peak after 20 s
DIVERGED_EE_ERROR_M = 0.5  # an end-effector error beyond this is a lost run, not a tracking figure


@dataclass(frozen=True)
class Check:
    """One acceptance check of the reproduction."""

    name: str
    passed: bool
    detail: str


def _run_one(args: tuple[str, Scenario]) -> tuple[str, dict, dict]:
    law, scenario = args
    t0 = time.perf_counter()
    log = run_in_process(law, scenario)
    wall = time.perf_counter() - t0
    m = metrics(log)
    m["wall_time_s"] = wall
    return law, m, log.arrays()


def run_laws(scenario: Scenario, laws=LAW_NAMES, *, jobs: int = 1) -> tuple[dict, dict]:
    """Run each law on ``scenario``; returns ({law: metrics}, {law: log arrays}).

    Runs are independent, so ``jobs`` > 1 runs them in parallel processes with
    bit-identical results.
    """
    work = [(law, scenario) for law in laws]
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            done = list(pool.map(_run_one, work))
    else:
        done = [_run_one(w) for w in work]
    return {law: m for law, m, _ in done}, {law: a for law, _, a in done}


def diverged(r: dict) -> str | None:
    """Why the run of metrics ``r`` was lost ("diverged at t = ... s: why"); None if it flew."""
    outcome = r.get("outcome", {"kind": "ok"})
    if outcome["kind"] == "ok":
        return None
    return f"{outcome['kind']} at t = {outcome['t_s']:.3f} s: {outcome['reason']}"


def _flies(r: dict) -> tuple[bool, str]:
    lost = diverged(r)
    if lost is not None:
        return False, f"physics {lost} (figures over the {r['flown_s']:.2f} s flown)"
    peak = r["ee_pos_err_max_m"]
    return peak is not None and peak < DIVERGED_EE_ERROR_M, f"max {_cm(peak)}"


def assess(results: dict, *, max_force_n: float) -> list[Check]:
    """The issue's acceptance checks on the per-law metrics (pure).

    A run whose physics diverged fails its "flies the helix" check with the time
    and the reason; its other figures cover only what was flown.
    """
    checks = [
        Check(
            f"{law} flies the helix (ee error < {DIVERGED_EE_ERROR_M} m throughout)",
            *_flies(r),
        )
        for law, r in results.items()
    ]
    a, mb, pid = (results.get(k) for k in ("adaptive", "model_based", "pid"))
    if a:
        peak = a["ee_pos_err_peak_after_20s_m"]
        checks.append(
            Check(
                "adaptive peak ee error after 20 s <= 1.5 cm",
                peak is not None and peak <= ADAPTIVE_PEAK_BOUND_M,
                f"{_cm(peak)} (paper: about 1 cm)",
            )
        )
    if a and pid:
        pa, pp = a["ee_pos_err_peak_after_20s_m"], pid["ee_pos_err_peak_after_20s_m"]
        ok = pa is not None and pp is not None and pp >= 2.0 * pa
        checks.append(
            Check("PID peak >= 2x adaptive peak", ok, f"PID {_cm(pp)} vs adaptive {_cm(pa)}")
        )
    if a and mb and pid:
        for key in ("vehicle_position_m", "joints_rad"):
            v = [r["lowlevel_rms"][key] for r in (a, mb, pid)]
            checks.append(
                Check(
                    f"RMS {key}: adaptive < model_based < pid",
                    None not in v and v[0] < v[1] < v[2],
                    " < ".join("n/a" if x is None else f"{x:.4g}" for x in v),
                )
            )
    for law, r in results.items():
        lo, hi = r["thrust_min_n"], r["thrust_max_n"]
        ok = lo is not None and lo >= 0.0 and hi <= max_force_n + 1e-9
        sat = r["saturated_steps"]
        checks.append(
            Check(
                f"{law}: rotor forces in [0, f_max]",
                ok,
                f"[{_num(lo, fmt='.3f')}, {_num(hi, fmt='.3f')}] N of f_max {max_force_n:.2f} N"
                + (f"; saturated (allocation limited) in {sat} steps" if sat else ""),
            )
        )
    return checks


def _cm(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{100 * x:.2f} cm"


def results_markdown(results: dict, checks: list[Check], scenario: Scenario) -> str:
    """``results.md``: our figures with the paper's beside them, then the checks."""
    rows = [
        ("ee position error peak after 20 s [cm]", lambda r: _num(r["ee_pos_err_peak_after_20s_m"], 100)),
        ("ee position error RMS [cm]", lambda r: _num(r["ee_pos_err_rms_m"], 100)),
        ("ee orientation error peak after 20 s [-]", lambda r: _num(r["ee_ori_err_peak_after_20s_rad"])),
        ("RMS vehicle position error [cm]", lambda r: _num(r["lowlevel_rms"]["vehicle_position_m"], 100)),
        ("RMS vehicle attitude error [rad]", lambda r: _num(r["lowlevel_rms"]["vehicle_attitude_rad"])),
        ("RMS joint error [rad]", lambda r: _num(r["lowlevel_rms"]["joints_rad"])),
        ("rotor thrust min / max [N]", lambda r: f"{_num(r['thrust_min_n'], fmt='.2f')} / {_num(r['thrust_max_n'], fmt='.2f')}"),
        ("joint torque max [N m]", lambda r: _num(r["torque_max_nm"])),
        ("disturbance peak x, y, z [N]", lambda r: ", ".join(_num(v, fmt=".2f") for v in r["disturbance_peak_n"].values())),
        ("allocation-saturated steps", lambda r: str(r["saturated_steps"])),
        ("guard-status steps (Remark 3.2)", lambda r: str(r["guard_steps"])),
        ("simulated time flown [s]", lambda r: f"{r['flown_s']:.2f}" + (" (diverged)" if diverged(r) else "")),
    ]  # fmt: skip
    laws = list(results)
    paper = {
        "ee position error peak after 20 s [cm]": "adaptive ~1, PID ~4",
        "disturbance peak x, y, z [N]": "5.8, 5.8, 1.6",
    }
    lines = [
        "# Reproduction of the paper's case study (Sec. 6)",
        "",
        f"Seed {scenario.seed}; plant {scenario.physics_rate_hz:g} Hz ({scenario.integrator}), controller "
        f"{scenario.control_rate_hz:g} Hz; eq. (73) from 20 s, eq. (74), measurement noise "
        f"{'on' if scenario.noise else 'off'}. Written by `amsitl reproduce`.",
        "",
        "| figure | " + " | ".join(laws) + " | paper |",
        "|---|" + "---|" * (len(laws) + 1),
    ]
    for name, fn in rows:
        lines.append(
            f"| {name} | "
            + " | ".join(fn(results[law]) for law in laws)
            + f" | {paper.get(name, '')} |"
        )
    lines += ["", "## Checks", ""]
    lines += [f"- {'PASS' if c.passed else 'FAIL'}: {c.name} — {c.detail}" for c in checks]
    return "\n".join(lines) + "\n"


def _num(x: float | None, scale: float = 1.0, *, fmt: str = ".3g") -> str:
    return "n/a" if x is None else f"{scale * x:{fmt}}"


def write_recordings(logs: dict, out_dir: Path, *, seed: int) -> list[Path]:
    """One Rerun recording per law, ``out_dir/<law>.rrd``, written after the runs (no cost in them)."""
    from types import SimpleNamespace

    from bridge.rerun_log import RunRecorder, new_recording_id
    from bridge.robot_description import RobotDescription

    desc = RobotDescription.load()
    paths = []
    for law, arrays in logs.items():
        path = out_dir / f"{law}.rrd"
        with RunRecorder(
            sink=f"save={path}",
            recording_id=new_recording_id(),
            desc=desc,
            recording_name=f"amsitl reproduce {law} seed {seed}",
        ) as rec:
            rec.log_desired_path(arrays["p_e_d"][::10])
            rec.log_run(SimpleNamespace(**arrays))
        paths.append(path)
    return paths


def reproduce(
    out_dir: Path,
    *,
    run: RunConfig | None = None,
    jobs: int = 1,
    rerun: bool = True,
    **settings,
) -> int:
    """Run the case study, write figures and results into ``out_dir``; 0 if every check passes.

    ``run``: what is flown (`deploy.run_config.RunConfig`; None: the paper's scenario),
    every law on it (its ``controller.law`` is not read); ``settings``: run-configuration
    settings by key over it (``seed=3``, ``duration_s=2.5``, ``integrator="RK4"``). A bad
    one raises `deploy.run_config.RunConfigError` before anything is written.
    """
    from bridge.robot_description import RobotDescription
    from deploy.figures import write_figures

    run = (run or RunConfig()).with_values(settings)
    run.check_command("reproduce")
    seed, duration_s = run.scenario.seed, run.scenario.duration_s
    scenario = run.scenario_of(trajectory=run.mission.trajectory())
    out_dir.mkdir(parents=True, exist_ok=True)
    results, logs = run_laws(scenario, jobs=jobs)
    checks = assess(results, max_force_n=RobotDescription.load().max_rotor_force_n)
    doc = {law: {k: v for k, v in r.items() if k != "wall_time_s"} for law, r in results.items()}
    doc["paper"] = PAPER
    doc["checks"] = [c.__dict__ for c in checks]
    doc["scenario"] = {"seed": seed, "duration_s": duration_s, "integrator": scenario.integrator}
    defaults = RunConfig().flat()  # and any other setting that is not the paper's
    doc["scenario"].update({k: v for k, v in run.flat().items() if defaults.get(k) != v})
    (out_dir / "results.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out_dir / "results.md").write_text(results_markdown(results, checks, scenario))
    flown = {law: a for law, a in logs.items() if len(a["t_s"])}  # a run lost at once: no curve
    figures = write_figures(flown, out_dir) if flown else []
    recordings = write_recordings(flown, out_dir, seed=seed) if rerun else []
    for law, r in results.items():
        lost = diverged(r)
        if lost is not None:
            print(f"{law:<12} DIVERGED: physics {lost} ({r['wall_time_s']:.1f} s wall)")
            continue
        print(
            f"{law:<12} ee peak after 20 s {_cm(r['ee_pos_err_peak_after_20s_m']):>9}  "
            f"RMS {_cm(r['ee_pos_err_rms_m']):>9}  saturated steps {r['saturated_steps']:>5}  "
            f"({r['wall_time_s']:.1f} s wall)"
        )
    for c in checks:
        print(f"{'PASS' if c.passed else 'FAIL'}  {c.name}: {c.detail}")
    print(
        f"wrote {out_dir / 'results.json'}, results.md, {len(figures)} figures"
        + (f" and {len(recordings)} Rerun recordings (<law>.rrd)" if recordings else "")
    )
    return 0 if all(c.passed for c in checks) else 1


def default_jobs() -> int:
    """Parallel runs: one per core, at most one per law."""
    return max(1, min(len(LAW_NAMES), os.cpu_count() or 1))
