"""The plant process's health report: the periodic line, the counters of the record, Rerun.

Read from a running `plant.node.PlantNode` (its lockstep, watchdog, receive
path, failures, crash detector, port and arm link counters); no I/O here but
the recorder `open_recorder` opens.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from plant.node_config import PlantNodeConfig

if TYPE_CHECKING:
    from plant.node import PlantNode

#: The plant's health counters as Rerun series (`plant.node.PlantNode._health_series`).
PLANT_HEALTH_SERIES = ("brakes", "timeouts", "stale_arm", "rejected_actuators", "arm_rejects",
                       "dropped_torques", "failures_active")  # fmt: skip


def health_line(node: PlantNode) -> str:
    """One line: sim time, sim/wall ratio, counters."""
    s = node.lock.stats
    wall = time.monotonic() - node.wall0_s if math.isfinite(node.wall0_s) else 0.0
    sim = s.sim_time_us * 1e-6
    ratio = sim / wall if wall > 0 else 0.0
    dec, port = node.input.decoder.stats, node.hil_port.counters
    return (
        f"health sim={sim:.3f}s wall={wall:.3f}s ratio={ratio:.2f}x frames={s.frames} "
        f"answers={s.answers} torques={s.torque_answers} brakes={s.brakes} "
        f"timeouts={s.timeouts} stale_arm={node.watchdog.episodes} "
        f"rejected_actuators={node.input.counters.rejected_actuators} "
        f"failures={len(node.failures.active())} crashed={int(node.crash.crash is not None)} "
        f"connections={port.connections} refused={port.refused} "
        f"silent_dropped={port.silent_dropped} garbage={dec.garbage_bytes} "
        f"bad_crc={dec.bad_crc} unknown_id={dec.unknown_id} "
        f"{node.arm_link_stats().summary()}"
    )


def health_counters(node: PlantNode) -> dict:
    """The health line's figures as a dict (for results.json)."""
    s = node.lock.stats
    wall = time.monotonic() - node.wall0_s if math.isfinite(node.wall0_s) else 0.0
    sim = s.sim_time_us * 1e-6
    return {
        "sim_time_s": sim,
        "wall_s": wall,
        "sim_wall_ratio": sim / wall if wall > 0 else 0.0,
        "frames": s.frames,
        "answers": s.answers,
        "torque_answers": s.torque_answers,
        "brakes": s.brakes,
        "timeouts": s.timeouts,
        "stale_arm": node.watchdog.episodes,
        "rejected_actuators": node.input.counters.rejected_actuators,
        "future_actuators": node.input.counters.future_actuators,
        "failure_commands": node.input.counters.failure_commands,
        "failure_commands_refused": node.failures.refused,
        "failures_active": node.failures.active(),
        "dropped_torques": node.dropped_torques,
        "crash": "" if node.crash.crash is None else node.crash.crash.reason,
        "crash_t_s": None if node.crash.crash is None else node.crash.crash.t_us * 1e-6,
        "diverged": node.diverged,
        "connections": node.hil_port.counters.connections,
        "dropped_connections": node.hil_port.counters.dropped,
        "refused_connections": node.hil_port.counters.refused,
        "silent_connections_dropped": node.hil_port.counters.silent_dropped,
        # the HIL parser's counters, over every connection (`bridge.mavlink_stream.DecoderStats`)
        "hil_frames": node.input.decoder.stats.frames,
        "hil_garbage_bytes": node.input.decoder.stats.garbage_bytes,
        "hil_bad_crc": node.input.decoder.stats.bad_crc,
        "hil_unknown_id": node.input.decoder.stats.unknown_id,
        "stop_reason": node.stop_reason,
        "arm_link": node.arm_link_stats().as_dict(),  # torque_cmd received, refused by reason
        # CPU time [s] of all threads (Zenoh's included) since frame 0, for the benchmark
        "cpu_loop_s": time.process_time() - node.cpu0_s if math.isfinite(node.cpu0_s) else 0.0,
    }


def open_recorder(cfg: PlantNodeConfig, desc, *, health):
    """The plant's Rerun recorder (imported only when asked for: rerun is slow to import)."""
    from bridge.rerun_log import RunRecorder, new_recording_id
    from bridge.rerun_sink import parse_sink
    from bridge.rerun_state import HEALTH_PLANT

    rec = RunRecorder(
        sink=parse_sink(cfg.rerun).for_process("plant"),
        recording_id=cfg.recording_id or new_recording_id(),
        desc=desc,
        vehicle_panels=True,
    )
    rec.state.add_probe(HEALTH_PLANT, PLANT_HEALTH_SERIES, health)
    return rec
