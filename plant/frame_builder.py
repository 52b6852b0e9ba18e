"""The frames the plant sends: sensor, truth and pose-feed messages of the state at t_k (pure).

Frame k (simulated time t_k = k * frame period, time_usec = t_k in us) is
HIL_SENSOR (id 0, all fields unless a sensor failed), HIL_STATE_QUATERNION
(truth), ODOMETRY (the noisy pose of the paper's "motion capture" feed, one
draw of `plant.physics.PoseFeedNoise` per frame from frame 0, the in-process
run's draws; velocities NaN = not measured), HIL_GPS every 100 ms and
HEARTBEAT every 1 s of simulated time, plus the joint state (noisy q of the
same draw) the shell sends on Zenoh. Every sensor and the pose feed go
through the failures in force (`plant.failures`).
"""

from __future__ import annotations

import mujoco
import numpy as np

from bridge.arm_messages import SEQ_MODULO, JointState
from bridge.hil import (
    encode_heartbeat,
    encode_hil_gps,
    encode_hil_sensor,
    encode_hil_state_quaternion,
)
from bridge.mavlink_stream import HilEncoder
from bridge.pose_feed import pose_feed_message
from plant.failures import FailureState
from plant.node_config import PlantNodeConfig
from plant.physics import Plant, PoseFeedNoise
from plant.sensors import (
    sample_barometer,
    sample_gps,
    sample_imu,
    sample_magnetometer,
    vehicle_kinematics,
)


class FrameBuilder:
    """Builds the bytes and the joint state of frame k from the plant state (no I/O).

    Parameters
    ----------
    plant : the physics.
    config : the plant settings.
    failures : the failures the sensors and the pose feed go through (default:
        a `FailureState` of the config's seed, with none in force).
    """

    def __init__(
        self, plant: Plant, config: PlantNodeConfig, failures: FailureState | None = None
    ) -> None:
        self.plant = plant
        self.config = config
        self.failures = failures or FailureState(seed=config.seed, enabled=config.failure_injection)
        self.encoder = HilEncoder()
        self.pose_noise = PoseFeedNoise(config.noise, config.seed)
        self.sensor_rng = np.random.default_rng([config.seed, 1])  # independent of the pose feed
        period = config.lockstep.frame_period_us
        self.frame_dt_s = period * 1e-6
        self.gps_every = max(1, round(100_000 / period))
        self.heartbeat_every = max(1, round(1_000_000 / period))

    def pose(self, k: int) -> tuple[bytes, JointState]:
        """Frame ``k``'s pose feed: the ODOMETRY bytes and the joint state (one noise draw)."""
        cfg = self.config
        t_us = k * cfg.lockstep.frame_period_us
        xi_meas = self.pose_noise.sample(self.plant.xi())  # qpos only: no mj_forward needed
        feed = self.failures.pose(xi_meas)  # after the draw: failures leave the noise stream alone
        data = self.encoder.pack(pose_feed_message(t_us, feed.xi, cfg.noise, quality=feed.quality))
        return data, JointState(seq=k % SEQ_MODULO, t_us=t_us, q_rad=xi_meas[6:12])

    def sensors(self, k: int) -> bytes:
        """Frame ``k``'s HIL_SENSOR, HIL_STATE_QUATERNION and, when due, HIL_GPS and HEARTBEAT."""
        cfg, plant = self.config, self.plant
        t_us = k * cfg.lockstep.frame_period_us
        mujoco.mj_forward(plant.model, plant.data)  # derived quantities of the current state
        kin = vehicle_kinematics(plant.model, plant.data)
        sens, rng = cfg.sensors, self.sensor_rng
        imu = sample_imu(
            R_WB=kin.R_WB,
            a_WB_W_m_s2=kin.a_WB_W_m_s2,
            omega_B_rad_s=kin.omega_B_rad_s,
            dt_s=self.frame_dt_s,
            config=sens,
            rng=rng,
        )
        mag = sample_magnetometer(R_WB=kin.R_WB, dt_s=self.frame_dt_s, config=sens, rng=rng)
        baro = sample_barometer(p_WB_W_m=kin.p_WB_W_m, config=sens, rng=rng)
        readings = self.failures.hil_sensor(imu, mag, baro)
        msgs = [
            encode_hil_sensor(time_usec=t_us, **vars(readings)),  # always: PX4's clock
            encode_hil_state_quaternion(time_usec=t_us, truth=kin, origin=sens.home),
        ]
        if k % self.gps_every == 0:
            gps = sample_gps(p_WB_W_m=kin.p_WB_W_m, v_WB_W_m_s=kin.v_WB_W_m_s, config=sens, rng=rng)
            gps = self.failures.gps(gps)  # drawn first either way: the noise stream stays aligned
            if gps is not None:
                msgs.append(encode_hil_gps(time_usec=t_us, **vars(gps)))
        if k % self.heartbeat_every == 0:
            msgs.append(encode_heartbeat())
        return b"".join(self.encoder.pack(m) for m in msgs)

    def build(self, k: int) -> tuple[bytes, JointState]:
        """Frame ``k``: the MAVLink bytes (sensors first, they drive PX4's clock) and joint state."""
        sensors = self.sensors(k)
        pose, joint_state = self.pose(k)
        return sensors + pose, joint_state
