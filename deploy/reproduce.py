"""`amsitl reproduce`: the paper's case study (Sec. 6) for the three laws, figures and numbers.

Runs the adaptive law, the same law without adaptation and the PID on the same
scenario and noise seed (in-process, deterministic), and writes into the output
directory the PNG equivalents of Figs. 3-8, ``results.json`` and ``results.md``
with the paper's reported figures beside ours and the issue's acceptance checks.

A profile is the gains file the laws fly (`profile_path`): ``default`` is
``controller/gains.toml``, ``paper`` the paper's law as printed
(``controller/profiles/paper.toml``). With several seeds the report is the first
seed's, plus per-law statistics over the seeds (`seed_statistics`).
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.gains_file import DEFAULT_PATH as DEFAULT_GAINS_PATH
from controller.gains_file import load_gains
from controller.laws import LAW_NAMES
from deploy.reproduce_inputs import (
    DEFAULT_PROFILE,
    SeedsError,
    profile_file,
    profile_path,
)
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


def lost_at(t_s: np.ndarray, ee_pos_err_m: np.ndarray) -> float | None:
    """First time [s] the end-effector error exceeds `DIVERGED_EE_ERROR_M`; None if never.

    A run the physics guard lets finish can still be lost (the vehicle tumbled onto
    the floor, where its state stays bounded): this says when.
    """
    over = np.flatnonzero(np.asarray(ee_pos_err_m) > DIVERGED_EE_ERROR_M)
    return float(t_s[over[0]]) if over.size else None


def _run_one(args: tuple[str, Scenario, str, bool]) -> tuple[str, int, dict, dict | None]:
    law, scenario, gains_path, keep_log = args
    t0 = time.perf_counter()
    log = run_in_process(law, scenario, config=load_gains(gains_path))
    wall = time.perf_counter() - t0
    m = metrics(log)
    arrays = log.arrays()
    m["lost_t_s"] = lost_at(arrays["t_s"], arrays["ee_pos_err_m"])
    m["wall_time_s"] = wall
    return law, scenario.seed, m, arrays if keep_log else None


def run_laws(
    scenario: Scenario, laws=LAW_NAMES, *, jobs: int = 1, gains_path: Path = DEFAULT_GAINS_PATH
) -> tuple[dict, dict]:
    """Run each law on ``scenario``; returns ({law: metrics}, {law: log arrays}).

    Runs are independent, so ``jobs`` > 1 runs them in parallel processes with
    bit-identical results.
    """
    results, logs, _ = run_seeds(scenario, (scenario.seed,), laws, jobs=jobs, gains_path=gains_path)
    return results, logs


def run_seeds(
    scenario: Scenario,
    seeds: tuple[int, ...],
    laws=LAW_NAMES,
    *,
    jobs: int = 1,
    gains_path: Path = DEFAULT_GAINS_PATH,
) -> tuple[dict, dict, dict]:
    """Run each law on ``scenario`` with each noise seed of ``seeds`` (``scenario.seed`` first).

    Returns ({law: metrics}, {law: log arrays}) of ``scenario.seed`` and
    {seed: {law: metrics}} of every seed; only ``scenario.seed``'s logs are kept.
    ``jobs`` > 1 runs them in parallel processes, bit-identical.
    """
    from dataclasses import replace

    seeds = (scenario.seed, *(s for s in seeds if s != scenario.seed))
    work = [
        (law, replace(scenario, seed=s), str(gains_path), s == scenario.seed)
        for s in seeds
        for law in laws
    ]
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            done = list(pool.map(_run_one, work))
    else:
        done = [_run_one(w) for w in work]
    per_seed: dict[int, dict] = {s: {} for s in seeds}
    for law, s, m, _ in done:
        per_seed[s][law] = m
    logs = {law: a for law, s, _, a in done if s == scenario.seed}
    return per_seed[scenario.seed], logs, per_seed


def _kind(r: dict) -> str:
    """How the run of metrics ``r`` ended: "ok", "diverged" or "crashed"."""
    return r.get("outcome", {"kind": "ok"})["kind"]


def stopped_early(r: dict) -> str | None:
    """Why the run of metrics ``r`` stopped early ("diverged at t = ... s: why", or
    "crashed at ..."); None if it flew to the end."""
    if _kind(r) == "ok":
        return None
    o = r["outcome"]
    return f"{o['kind']} at t = {o['t_s']:.3f} s: {o['reason']}"


def fate(r: dict) -> str:
    """How the run of metrics ``r`` ended, in words: finished, diverged or lost, and when."""
    stop = stopped_early(r)
    if stop is not None:
        physics = "physics " if _kind(r) == "diverged" else ""
        return f"{physics}{stop} (figures over the {r['flown_s']:.2f} s flown)"
    t_lost = r.get("lost_t_s")
    if t_lost is not None:
        return (
            f"lost at t = {t_lost:.3f} s (ee error beyond {_cm(DIVERGED_EE_ERROR_M)}; the physics "
            f"held, flown to {r['flown_s']:.2f} s, ee max {_cm(r['ee_pos_err_max_m'])})"
        )
    return f"finished ({r['flown_s']:.2f} s, ee max {_cm(r['ee_pos_err_max_m'])})"


def _flies(r: dict) -> tuple[bool, str]:
    if stopped_early(r) is not None or r.get("lost_t_s") is not None:
        return False, fate(r)
    peak = r["ee_pos_err_max_m"]
    return peak is not None and peak < DIVERGED_EE_ERROR_M, f"max {_cm(peak)}"


def finished(r: dict) -> bool:
    """The run flew the task to the end: no physics divergence, never lost."""
    return (
        stopped_early(r) is None and r.get("lost_t_s") is None and r["ee_pos_err_max_m"] is not None
    )


def seed_statistics(per_seed: dict[int, dict]) -> dict:
    """Per law over the seeds: runs, finished, diverged, crashed, lost; median and max of
    the peak after 20 s and of the RMS over the finished runs (None if none finished).

    ``per_seed``: {seed: {law: metrics}} (`run_laws`). Diverged, crashed and lost runs
    are counted, not averaged: their figures are those of a lost vehicle.
    """
    laws = list(next(iter(per_seed.values())))
    out = {}
    for law in laws:
        rs = [per_seed[s][law] for s in per_seed]
        ok = [r for r in rs if finished(r)]

        def stat(key, ok=ok):
            v = [r[key] for r in ok if r[key] is not None]
            return (
                {"median": float(np.median(v)), "max": float(np.max(v))}
                if v
                else {"median": None, "max": None}
            )

        out[law] = {
            "seeds": list(per_seed),
            "runs": len(rs),
            "finished": len(ok),
            "diverged": sum(_kind(r) == "diverged" for r in rs),
            "crashed": sum(_kind(r) == "crashed" for r in rs),
            "lost": sum(stopped_early(r) is None and r.get("lost_t_s") is not None for r in rs),
            "ee_pos_err_peak_after_20s_m": stat("ee_pos_err_peak_after_20s_m"),
            "ee_pos_err_rms_m": stat("ee_pos_err_rms_m"),
            "per_seed": {
                str(s): {
                    "finished": finished(per_seed[s][law]),
                    "fate": fate(per_seed[s][law]),
                    "lost_t_s": per_seed[s][law].get("lost_t_s"),
                    "ee_pos_err_peak_after_20s_m": per_seed[s][law]["ee_pos_err_peak_after_20s_m"],
                    "ee_pos_err_rms_m": per_seed[s][law]["ee_pos_err_rms_m"],
                }
                for s in per_seed
            },
        }
    return out


def seeds_markdown(stats: dict) -> str:
    """The over-the-seeds section of ``results.md`` (`seed_statistics`)."""
    laws = list(stats)
    seeds = next(iter(stats.values()))["seeds"]
    lines = [
        f"## Over seeds {', '.join(map(str, seeds))}",
        "",
        "Median / max over the runs that finished (neither diverged, crashed nor lost: ee "
        f"error beyond {_cm(DIVERGED_EE_ERROR_M)}); the others are counted.",
        "",
        "| figure | " + " | ".join(laws) + " |",
        "|---|" + "---|" * len(laws),
    ]
    for name, key in (
        ("ee position error peak after 20 s [cm]", "ee_pos_err_peak_after_20s_m"),
        ("ee position error RMS [cm]", "ee_pos_err_rms_m"),
    ):
        cells = [
            f"{_num(stats[law][key]['median'], 100)} / {_num(stats[law][key]['max'], 100)}"
            for law in laws
        ]
        lines.append(f"| {name}, median / max | " + " | ".join(cells) + " |")
    for name in ("runs", "finished", "diverged", "crashed", "lost"):
        lines.append(f"| {name} | " + " | ".join(str(stats[law][name]) for law in laws) + " |")
    lines += ["", "| seed | " + " | ".join(laws) + " |", "|---|" + "---|" * len(laws)]
    for s in seeds:
        cells = []
        for law in laws:
            r = stats[law]["per_seed"][str(s)]
            cells.append(
                f"{_num(r['ee_pos_err_peak_after_20s_m'], 100)} cm"
                if r["finished"]
                else r["fate"].split(" (")[0]
            )
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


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


def results_markdown(
    results: dict, checks: list[Check], scenario: Scenario, *, profile: str = DEFAULT_PROFILE
) -> str:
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
        ("simulated time flown [s]", lambda r: f"{r['flown_s']:.2f}" + (f" ({_kind(r)})" if stopped_early(r) else "")),
        ("outcome", fate),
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
        f"{'on' if scenario.noise else 'off'}; gains: profile `{profile}` "
        f"({profile_file(profile)}). Written by `amsitl reproduce`.",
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
    profile: str = DEFAULT_PROFILE,
    seeds: tuple[int, ...] | None = None,
    **settings,
) -> int:
    """Run the case study, write figures and results into ``out_dir``; 0 if every check passes.

    ``run``: what is flown (`deploy.run_config.RunConfig`; None: the paper's scenario),
    every law on it (its ``controller.law`` is not read); ``settings``: run-configuration
    settings by key over it (``seed=3``, ``duration_s=2.5``, ``integrator="RK4"``). A bad
    one raises `deploy.run_config.RunConfigError` before anything is written.
    ``profile``: the gains (`profile_path`); an unknown one raises `ProfileError`, a file
    that does not load `controller.config.GainsError`, both before anything is written.
    ``seeds``: the first one's report (the run's seed is then not used) plus per-law
    statistics over all (`seed_statistics`) in ``results.json`` ("seeds") and
    ``results.md``; the checks are the first seed's.
    """
    from bridge.robot_description import RobotDescription
    from deploy.figures import write_figures

    run = (run or RunConfig()).with_values(settings)
    run.check_command("reproduce")
    gains_path = profile_path(profile)
    load_gains(gains_path)  # a bad file fails here, before any run
    if seeds is not None:
        if not seeds:
            raise SeedsError("seeds: none given")
        run = run.with_values({"seed": seeds[0]})
    seed, duration_s = run.scenario.seed, run.scenario.duration_s
    scenario = run.scenario_of(trajectory=run.mission.trajectory())
    out_dir.mkdir(parents=True, exist_ok=True)
    results, logs, per_seed = run_seeds(
        scenario, seeds or (seed,), jobs=jobs, gains_path=gains_path
    )
    checks = assess(results, max_force_n=RobotDescription.load().max_rotor_force_n)
    doc = {law: {k: v for k, v in r.items() if k != "wall_time_s"} for law, r in results.items()}
    doc["paper"] = PAPER
    doc["checks"] = [c.__dict__ for c in checks]
    doc["scenario"] = {
        "seed": seed,
        "duration_s": duration_s,
        "integrator": scenario.integrator,
        "profile": profile,
    }
    defaults = RunConfig().flat()  # and any other setting that is not the paper's
    doc["scenario"].update({k: v for k, v in run.flat().items() if defaults.get(k) != v})
    md = results_markdown(results, checks, scenario, profile=profile)
    stats = seed_statistics(per_seed) if seeds is not None else None
    if stats is not None:
        doc["seeds"] = stats
        md += "\n" + seeds_markdown(stats)
    (out_dir / "results.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out_dir / "results.md").write_text(md)
    flown = {law: a for law, a in logs.items() if len(a["t_s"])}  # a run lost at once: no curve
    figures = write_figures(flown, out_dir) if flown else []
    recordings = write_recordings(flown, out_dir, seed=seed) if rerun else []
    print(f"profile {profile} ({profile_file(profile)}), seed {seed}")
    for law, r in results.items():
        if stopped_early(r) is not None:
            print(f"{law:<12} {_kind(r).upper()}: {fate(r)} ({r['wall_time_s']:.1f} s wall)")
            continue
        if r["lost_t_s"] is not None:
            print(f"{law:<12} LOST: {fate(r)} ({r['wall_time_s']:.1f} s wall)")
            continue
        print(
            f"{law:<12} ee peak after 20 s {_cm(r['ee_pos_err_peak_after_20s_m']):>9}  "
            f"RMS {_cm(r['ee_pos_err_rms_m']):>9}  saturated steps {r['saturated_steps']:>5}  "
            f"({r['wall_time_s']:.1f} s wall)"
        )
    for c in checks:
        print(f"{'PASS' if c.passed else 'FAIL'}  {c.name}: {c.detail}")
    for law, st in (stats or {}).items():
        peak, rms = st["ee_pos_err_peak_after_20s_m"], st["ee_pos_err_rms_m"]
        print(
            f"seeds {','.join(map(str, st['seeds']))} {law:<12} finished {st['finished']}/{st['runs']}"
            f" (diverged {st['diverged']}, crashed {st['crashed']}, lost {st['lost']}); peak after 20 s median "
            f"{_cm(peak['median'])} max {_cm(peak['max'])}; RMS median {_cm(rms['median'])} "
            f"max {_cm(rms['max'])}"
        )
    print(
        f"wrote {out_dir / 'results.json'}, results.md, {len(figures)} figures"
        + (f" and {len(recordings)} Rerun recordings (<law>.rrd)" if recordings else "")
    )
    return 0 if all(c.passed for c in checks) else 1


def default_jobs() -> int:
    """Parallel runs: one per core, at most one per law."""
    return max(1, min(len(LAW_NAMES), os.cpu_count() or 1))
