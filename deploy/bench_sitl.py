"""``amsitl bench sitl``: the paper's scenario through the processes vs in-process.

Both runs fly the same law, seed and simulated duration, one after the other
in the same invocation (so on the same machine load):

* in-process: `deploy.scenario.run_in_process` (the wire modelled), wall time
  of the whole call (set-up included, ~0.1 s);
* processes: `deploy.sitl.Launcher` in strict lockstep, unpaced; the stepping
  wall time is the plant's, from frame 0 to the end (start-up excluded, it is
  printed separately), and each process's CPU time per frame over the same span.

Printed: sim/wall of each, their ratio (the process overhead), the CPU per
frame, and the largest difference between the two end-effector error series
(0 when the runs agree bit for bit).
"""

from __future__ import annotations

import io
import tempfile
import time
from pathlib import Path

import numpy as np


def bench_sitl(*, duration_s: float = 10.0, law: str = "adaptive", seed: int = 0) -> dict:
    """Run both, print the figures, return them."""
    from deploy.run_config import RunConfig
    from deploy.scenario import Scenario, run_in_process
    from deploy.sitl import Launcher, free_instance
    from deploy.sitl_config import SitlConfig

    t0 = time.perf_counter()
    log = run_in_process(law, Scenario(seed=seed, duration_s=duration_s))
    wall_in = time.perf_counter() - t0

    def launch(rerun: bool):
        with tempfile.TemporaryDirectory() as tmp:
            config = SitlConfig(
                run=RunConfig().with_values({"law": law, "seed": seed, "duration_s": duration_s}),
                mode="autostart",  # the controller arms itself: the run equals the in-process one
                rerun=f"save={Path(tmp) / 'run.rrd'}" if rerun else "",
                out_dir=Path(tmp),
                instance=free_instance(),
            )
            outcome = Launcher(config, log=io.StringIO()).launch()  # children's lines: not shown
        if outcome.code != 0:
            raise RuntimeError(f"the SITL run failed (exit {outcome.code})")
        return outcome

    outcome = launch(False)
    with_rerun = launch(True)  # each process saves its share
    plant = outcome.results["health"]["plant"]
    ctrl = outcome.results["health"]["controller"]
    frames = max(plant["frames"], 1)
    ee_in = log.arrays()["ee_pos_err_m"]
    ee_sitl = outcome.log.arrays()["ee_pos_err_m"]
    figures = {
        "sim_s": duration_s,
        "in_process_wall_s": wall_in,
        "in_process_ratio": duration_s / wall_in,
        "sitl_stepping_wall_s": plant["wall_s"],
        "sitl_ratio": plant["sim_wall_ratio"],
        "sitl_total_wall_s": outcome.wall_s,
        "sitl_startup_wall_s": outcome.connect_wall_s,
        "process_overhead": plant["wall_s"] / wall_in,
        "sitl_ratio_with_rerun": with_rerun.results["health"]["plant"]["sim_wall_ratio"],
        "plant_cpu_us_per_frame": plant["cpu_loop_s"] / frames * 1e6,
        "controller_cpu_us_per_frame": ctrl["cpu_loop_s"] / max(ctrl["frames"], 1) * 1e6,
        "in_process_us_per_step": wall_in / len(ee_in) * 1e6,
        "ee_err_max_abs_diff_m": float(np.max(np.abs(ee_in - ee_sitl)))
        if ee_in.shape == ee_sitl.shape
        else float("nan"),
    }
    f = figures
    print(f"{law}, seed {seed}, {duration_s:g} s simulated, strict lockstep, unpaced")
    print(
        f"in-process : {f['in_process_wall_s']:7.2f} s wall  {f['in_process_ratio']:6.2f}x real time"
        f"  ({f['in_process_us_per_step']:.0f} us per 5 ms step)"
    )
    print(
        f"processes  : {f['sitl_stepping_wall_s']:7.2f} s wall  {f['sitl_ratio']:6.2f}x real time"
        f"  (start-up {f['sitl_startup_wall_s']:.2f} s, whole launch {f['sitl_total_wall_s']:.2f} s)"
    )
    print(f"overhead   : processes / in-process wall = {f['process_overhead']:.2f}")
    slower = f["sitl_ratio"] / f["sitl_ratio_with_rerun"] - 1.0
    print(
        f"Rerun      : {f['sitl_ratio_with_rerun']:6.2f}x real time saving both shares "
        f"({100 * slower:+.1f} % wall against Rerun off, same run)"
    )
    print(
        f"CPU/frame  : plant {f['plant_cpu_us_per_frame']:.0f} us, "
        f"controller {f['controller_cpu_us_per_frame']:.0f} us (all threads)"
    )
    print(
        f"equality   : max |ee error (processes) - ee error (in-process)| = "
        f"{f['ee_err_max_abs_diff_m']:.3g} m"
    )
    return figures
