"""The results of a SITL run: the processes' records merged into one log, and results.json.

The plant records, per frame, the true xi, the controls it applied and the disturbance
(`plant.node.TruthRecord`); the controller records, per control step, its reference and
status (`controller.node.ControllerRecord`). `merge_records` pairs them into the
in-process run's log (`deploy.scenario.RunLog`), to the last bit when the runs agree;
`write_results` writes ``results.json`` from it (module notes of `deploy.sitl`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from deploy.sitl_config import CONTROLLER_LOG, PLANT_RECORD, SitlConfig


def merge_records(plant_path: Path, controller_path: Path, robot, *, t_end_s: float = math.inf):
    """The run's `deploy.scenario.RunLog` from the plant's truth and the controller's log.

    One entry per control step before ``t_end_s`` [s]; each is paired with the plant
    frame of the same time_usec (the truth at that instant and the controls applied
    over it).
    """
    from deploy.scenario import RunLog

    # dict(): an NpzFile reads its array from disk at every [] (quadratic in a loop)
    with np.load(plant_path) as f:
        plant = dict(f)
    with np.load(controller_path) as f:
        ctrl = dict(f)
    row_of = {int(t): i for i, t in enumerate(plant["t_us"])}
    log = RunLog()
    for j, t_us in enumerate(ctrl["t_us"]):
        i = row_of.get(int(t_us))
        if i is None:  # a step the plant did not simulate (the last frame's answer)
            continue
        if int(t_us) * 1e-6 >= t_end_s:  # the tail after a mission's end
            break
        log.record(
            robot,
            t_s=float(int(t_us) * 1e-6),
            ref_p_W_m=ctrl["ref_p_W_m"][j],
            ref_R_WE=ctrl["ref_R_WE"][j],
            xi_r=ctrl["xi_r"][j],
            delta_hat_norm=float(ctrl["delta_hat_norm"][j]),
            status=int(ctrl["status"][j]),
            saturated=bool(ctrl["saturated"][j]),
            xi_true=plant["xi"][i],
            applied=plant["applied"][i],
            disturbance_n=plant["disturbance_n"][i],
        )
        if "payload_estimate_kg" in ctrl:  # absent from a log written before it existed
            log.payload_estimate_kg = float(ctrl["payload_estimate_kg"][j])
    health = {
        "plant": json.loads(str(plant["health"])),
        "controller": json.loads(str(ctrl["counters"])),
    }
    return log, health


def tracking_lines(m: dict) -> list[str]:
    """The tracking figures of a results dict, one per line."""

    def cm(v):
        return "n/a" if v is None else f"{100.0 * v:.2f} cm"

    return [
        f"end-effector position error: peak after 20 s {cm(m['ee_pos_err_peak_after_20s_m'])}, "
        f"RMS {cm(m['ee_pos_err_rms_m'])}",
        f"end-effector orientation error RMS {m['ee_ori_err_rms_rad']:.4f} rad; "
        f"thrust {m['thrust_min_n']:.2f}..{m['thrust_max_n']:.2f} N; "
        f"saturated steps {m['saturated_steps']} of {m['control_steps']}",
    ]


def write_results(cfg: SitlConfig, outcome, controller_lines: list[str], say) -> None:
    """Write ``cfg.out_dir/results.json`` from the records; after a failure, over what was flown.

    ``outcome``: the launch's `deploy.sitl.SitlOutcome` (its ``results`` and ``log`` are
    set for a complete run); ``controller_lines``: the controller's stderr (``--gcs``:
    the missions flown); ``say``: where the summary lines go.
    """
    from bridge.robot_description import RobotDescription
    from controller.model import RobotModel
    from deploy.scenario import metrics
    from mission.figures import parse_figures

    complete = outcome.code == 0  # EXIT_OK
    try:
        log, health = merge_records(
            cfg.out_dir / PLANT_RECORD,
            cfg.out_dir / CONTROLLER_LOG,
            RobotModel(RobotDescription.load()),
            t_end_s=cfg.mission_window_s,
        )
    except (OSError, ValueError, KeyError) as exc:
        if complete:
            raise
        say(f"no results.json: the records cannot be merged ({exc})")
        return
    if not log.t_s:
        if complete and not cfg.gcs:
            raise ValueError("the records of a complete run share no control step")
        say("no results.json: nothing was flown")
        return
    m = metrics(log)
    window, flown = cfg.mission_window_s, log.t_s[-1]
    results = {
        cfg.law: m,  # the layout of `amsitl reproduce`'s results.json, one law
        "run": {
            "complete": complete,
            "exit_code": outcome.code,
            "error": outcome.error,
            "flown_s": log.t_s[-1],
        },
        "scenario": {
            "seed": cfg.seed,
            "duration_s": window if math.isfinite(window) else flown,
        },
        "health": health,
        "sitl": {
            "lockstep": "strict",
            "speed_factor": cfg.speed_factor,
            "instance": cfg.instance,
            "wall_s": outcome.wall_s,
        },
    }
    if cfg.gcs:
        from deploy.sitl_gcs import missions_flown

        results["run"]["stopped_by"] = outcome.stopped_by
        results["missions"] = missions_flown(controller_lines)
    if cfg.has_mission:
        figures = None
        for _, line in outcome.client_lines:
            if line.startswith("figures: "):
                figures = parse_figures(line.removeprefix("figures: "))
        results["scenario"]["mission"] = list(cfg.mission_args)
        results["mission"] = {
            "figures_from_vehicle": None if figures is None else vars(figures),
            "wall_s_to_completion": outcome.mission_wall_s,
        }
    (cfg.out_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    if not complete:
        say(
            f"wrote {cfg.out_dir / 'results.json'} over the {log.t_s[-1]:.2f} s flown "
            "before the failure (run.complete false)"
        )
        return
    outcome.results, outcome.log = results, log
    p = health["plant"]
    pace = (
        "the wall time includes the wait at the start gate"
        if cfg.gcs
        else f"{p['sim_wall_ratio']:.1f}x real time"
    )
    say(
        f"{cfg.law}: {p['sim_time_s']:.2f} s simulated in {p['wall_s']:.2f} s "
        f"({pace}), {p['frames']} frames, "
        f"timeouts {p['timeouts']}, stale arm {p['stale_arm']}"
    )
    if cfg.gcs:
        for k, flown in enumerate(results["missions"]):
            end = flown["complete_sim_t_s"]
            say(
                f"mission {k + 1}: {flown['kind']}, {flown['duration_s']:.1f} s, "
                + ("not completed" if end is None else f"completed at sim t={end:.3f} s")
            )
    if cfg.has_mission:
        say(f"mission complete {outcome.mission_wall_s:.1f} s after launch")
    say("truth over the mission (plant record):")
    for line in tracking_lines(m):
        say(line)
    say(f"wrote {cfg.out_dir / 'results.json'}")
