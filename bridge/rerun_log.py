"""Rerun logging of a run: buffered per step, sent in columns, never in the loop's way.

One `RunRecorder` per process. Every process of a run (plant, controller) and
the in-process runner use the same ``recording_id``, so the viewer shows one
recording on the ``sim_time`` timeline (a duration in seconds of simulated time).

Why buffers. Measured with rerun-sdk 0.41 here: one ``rr.log`` of a Transform3D
costs ~76 us from Python and a whole step ~290 us, which alone would cut a
1 kHz plant from ~100x to ~19x real time. `log_step` therefore only copies its
inputs into preallocated numpy rows (a few microseconds); every
``flush_every`` steps the rows go out with ``send_columns`` (one call per entity
for the whole block), the 3D part only every ``decimation_3d``-th step, and the
arm's link poses are computed then, vectorised over the block
(`bridge.rerun_scene.ArmKinematics`). Rerun's own threads encode and write, so
a sink never blocks the caller; an error while sending is counted and reported
once, never raised into the loop (unless ``strict``).

Inputs are copied, never kept or modified: logging cannot change a result.

Measured here (`bench_recorder`, 2 shared cores): ~13-19 us per full
controller step amortised at the defaults (3D every 4th step, flush every
500), against ~2 us for a no-op call; each flush is one ~5-10 ms stall
(~17 ``send_columns`` of ~0.2 ms each, a fixed cost per call), so larger blocks
are cheaper and a thread would not help (the sends hold the GIL). Inside
`deploy.scenario.run_in_process` the run took +0.4 % with identical results.

Hooking in::

    rec = RunRecorder(sink="save=out/run.rrd", recording_id=run_id, desc=desc)
    rec.log_desired_path(p_W_m)              # once, static
    for each control step:
        rec.log_step(t_s=t, xi=xi_true, p_e_d=ref.p_W_m, rotor_forces_n=f, ...)
    rec.close()                              # or use it as a context manager

or, after the fact, ``rec.log_run(runlog)`` with a `deploy.scenario.RunLog`.
"""

from __future__ import annotations

import atexit
import math
import tempfile
import time
import uuid
import warnings
import weakref
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np

from bridge import rerun_scene as scene
from bridge.rerun_columns import (
    SCALAR_COLUMNS,
    SCALAR_WIDTHS,
    SCENE_COLUMNS,
    SCENE_WIDTHS,
    Rows,
    send_scalars,
    send_scene,
)
from bridge.rerun_sink import SinkSpec, open_stream, parse_sink
from bridge.rerun_state import StateLog, level_of_text

Array = np.ndarray


def new_recording_id() -> str:
    """A fresh recording id for one run (pass the same string to every process)."""
    return str(uuid.uuid4())


# Fixed column slices, so log_step does no dictionary look-ups.
_F, _TAU, _D = (SCALAR_COLUMNS[k] for k in ("rotor_forces_n", "joint_torques_nm", "disturbance_n"))
_NORMS = slice(SCALAR_COLUMNS["ee_pos_err_m"].start, SCALAR_COLUMNS["saturated"].stop)
_XI, _PE, _RE, _PED, _SF, _SD = (SCENE_COLUMNS[k] for k in SCENE_WIDTHS)


class RunRecorder:
    """Buffered Rerun logging of one run (one process's share of it).

    Parameters
    ----------
    sink : a `SinkSpec` or a ``--rerun`` string (``save=PATH.rrd``, ``spawn``,
        ``connect[=URL]``, ``web[=PORT[:GRPC_PORT]]``), see `bridge.rerun_sink`.
    recording_id : shared by all processes of the run (`new_recording_id`).
    desc : `bridge.robot_description.RobotDescription` (duck-typed). With it the robot's
        geometry is logged once and the arm's links are posed from xi; without
        it only frames, arrows and series are logged (e.g. the controller process
        when the plant draws the robot).
    decimation_3d : log the 3D scene every n-th `log_step` (scalars: every step).
    flush_every : send the buffered steps every n-th `log_step`; bounds what a
        killed process loses (n steps) and the size of one send.
    blueprint : send the paper layout (`bridge.rerun_scene.paper_blueprint`).
    vehicle_panels : with the vehicle's panels (events, state, health counters:
        what the SITL processes log through ``state``, `bridge.rerun_state`);
        False for in-process runs, which have no vehicle.
    recording_name : shown in the viewer.
    strict : raise errors while sending instead of counting them (tests).
    """

    def __init__(
        self,
        *,
        sink: SinkSpec | str,
        recording_id: str,
        desc: Any | None = None,
        decimation_3d: int = 4,
        flush_every: int = 500,
        blueprint: bool = True,
        vehicle_panels: bool = False,
        recording_name: str | None = None,
        strict: bool = False,
    ) -> None:
        if decimation_3d < 1 or flush_every < 1:
            raise ValueError(
                f"decimation_3d and flush_every must be >= 1, got {decimation_3d}, {flush_every}"
            )
        self.sink = parse_sink(sink) if isinstance(sink, str) else sink
        self.decimation_3d = int(decimation_3d)
        self.flush_every = int(flush_every)
        self.strict = strict
        self.send_errors = 0
        self.steps_logged = 0
        self.flushes = 0
        self.max_flush_s = 0.0
        self._closed = False
        self._kin = scene.ArmKinematics.from_description(desc) if desc is not None else None
        self._scalars = Rows(self.flush_every, SCALAR_WIDTHS)
        self._scene = Rows(math.ceil(self.flush_every / self.decimation_3d) + 1, SCENE_WIDTHS)
        self.rec, self.address = open_stream(
            self.sink,
            recording_id=recording_id,
            blueprint=scene.paper_blueprint(vehicle=vehicle_panels) if blueprint else None,
            recording_name=recording_name,
        )
        #: Text lines and sampled series (`bridge.rerun_state`), sent with each flush.
        self.state = StateLog(self.rec)
        if self.address:
            print(f"rerun web viewer: {self.address}", flush=True)
        scene.log_series_styles(self.rec)
        if desc is not None:
            scene.log_robot(self.rec, desc)
        # A normal exit without close() must not lose the last block (atexit runs
        # this before Rerun's own shutdown hook, registered earlier at import).
        ref = weakref.ref(self)
        self._atexit = lambda: (r := ref()) is not None and r.close()
        atexit.register(self._atexit)

    # ------------------------------------------------------------------ static
    def log_desired_path(self, p_W_m: Array) -> None:
        """The desired end-effector path (N, 3) [m], static; e.g. ``traj.at(t).p_W_m`` sampled."""
        self._guard(scene.log_desired_path, self.rec, p_W_m)

    # ------------------------------------------------------------------ per step
    def log_step(
        self,
        *,
        t_s: float,
        xi: Array | None = None,
        p_e: Array | None = None,
        R_e: Array | None = None,
        p_e_d: Array | None = None,
        rotor_forces_n: Array | None = None,
        joint_torques_nm: Array | None = None,
        disturbance_n: Array | None = None,
        ee_pos_err_m: float | None = None,
        ee_ori_err_rad: float | None = None,
        vehicle_pos_err_m: float | None = None,
        vehicle_att_err_rad: float | None = None,
        joint_err_rad: float | None = None,
        delta_hat_norm: float | None = None,
        status: int | None = None,
        saturated: bool | None = None,
    ) -> None:
        """Buffer one step; every argument but ``t_s`` is optional (None: not logged).

        Parameters
        ----------
        t_s : simulated time [s].
        xi : (12,) true configuration [p_b (m, world), psi theta phi (rad, ZYX), q (rad)];
            poses the vehicle, the arm and the end effector.
        p_e, R_e : (3,) [m], (3, 3) end-effector pose, used only without ``xi``.
        p_e_d : (3,) desired end-effector position [m].
        rotor_forces_n : (8,) rotor thrusts [N]. joint_torques_nm : (6,) [N m].
        disturbance_n : (3,) d[0:3] of eq. (73) [N] (the force on the vehicle is -d).
        ee_pos_err_m .. joint_err_rad : error norms (paper Figs 4-5).
        delta_hat_norm : norm of the adaptive estimate. status : `controller.laws.Status`.
        saturated : whether the allocation saturated.
        """
        # Slice assignment copies: the caller's arrays are neither kept nor changed.
        b = self._scalars
        i = b.n
        row = b.v[i]
        b.t[i] = t_s
        if rotor_forces_n is not None:
            row[_F] = rotor_forces_n
        if joint_torques_nm is not None:
            row[_TAU] = joint_torques_nm
        if disturbance_n is not None:
            row[_D] = disturbance_n[0:3]
        # None becomes NaN: "not logged at this step".
        row[_NORMS] = (
            ee_pos_err_m,
            ee_ori_err_rad,
            vehicle_pos_err_m,
            vehicle_att_err_rad,
            joint_err_rad,
            delta_hat_norm,
            status,
            saturated,
        )
        b.n = i + 1
        if self.steps_logged % self.decimation_3d == 0 and (xi is not None or p_e is not None):
            s = self._scene
            j = s.n
            row = s.v[j]
            s.t[j] = t_s
            if xi is not None:
                row[_XI] = xi
            if p_e is not None:
                row[_PE] = p_e
            if R_e is not None:
                row[_RE] = np.ravel(R_e)
            if p_e_d is not None:
                row[_PED] = p_e_d
            if rotor_forces_n is not None:
                row[_SF] = rotor_forces_n
            if disturbance_n is not None:
                row[_SD] = disturbance_n[0:3]
            s.n = j + 1
        self.steps_logged += 1
        self.tick(t_s)
        if self.steps_logged % self.flush_every == 0:
            self.flush()

    def tick(self, t_s: float) -> None:
        """Sample the state probes if one is due at simulated time ``t_s`` [s] (every step
        does this; a process calls it on frames it does not log, e.g. while disarmed)."""
        state = self.state
        state.last_t_s = t_s
        if t_s >= state.next_sample_s:
            self._guard(state.sample, t_s)
            if state.pending >= self.flush_every:  # frames without steps flush too
                self.flush()

    def log_text(self, t_s: float, entity: str, text: str, level: str | None = None) -> None:
        """A line on the TextLog ``entity`` at simulated time ``t_s`` [s] (sent at the flush).

        ``level``: Rerun's (INFO, WARN, ERROR, CRITICAL, DEBUG); None: from the text's
        start (``error:`` ERROR, ``warning:`` WARN, else INFO: `bridge.rerun_state.level_of_text`).
        """
        self.state.text(t_s, entity, text, level or level_of_text(text))

    # ------------------------------------------------------------------ whole runs
    def log_run(self, log: Any, *, xi: Array | None = None) -> None:
        """Write a whole `deploy.scenario.RunLog` (or anything with its fields) at once.

        Parameters
        ----------
        log : the run's series (lists or arrays, one row per control step).
        xi : (N, 12) true configurations, if the caller kept them; default
            ``log.xi`` when present. Without them the 3D scene shows the
            end-effector trail and the desired point, but no vehicle or arm.
        """
        self.flush()
        t = np.asarray(log.t_s, dtype=float)
        for name in scene.SCALAR_SERIES:
            values = getattr(log, name, None)
            if values is not None and len(values):
                self._guard(send_scalars, self.rec, name, t, np.asarray(values, dtype=float))
        if xi is None:
            xi = getattr(log, "xi", None)
        idx = np.arange(0, len(t), self.decimation_3d)

        def rows(values: Any, width: int) -> Array:
            if values is None or not len(values):
                return np.full((len(idx), width), np.nan)
            return np.asarray(values, dtype=float).reshape(len(t), -1)[idx, :width]

        self._guard(
            send_scene,
            self.rec,
            self._kin,
            t=t[idx],
            xi=rows(xi, 12),
            p_e=rows(getattr(log, "p_e", None), 3),
            R_e=np.full((len(idx), 9), np.nan),
            p_e_d=rows(getattr(log, "p_e_d", None), 3),
            rotor_forces_n=rows(getattr(log, "rotor_forces_n", None), 8),
            disturbance_n=rows(getattr(log, "disturbance_n", None), 3),
        )

    # ------------------------------------------------------------------ sending
    def flush(self) -> None:
        """Send what is buffered (called every ``flush_every`` steps and on close)."""
        t0 = time.perf_counter()
        b = self._scalars
        for name in scene.SCALAR_SERIES:
            t, v = b.column(name)
            if len(t):
                self._guard(send_scalars, self.rec, name, t, v)
        self._guard(self.state.flush)
        s = self._scene
        if s.n:
            v = s.v[: s.n]
            self._guard(
                send_scene,
                self.rec,
                self._kin,
                t=s.t[: s.n].copy(),
                **{name: v[:, sl].copy() for name, sl in s.slices.items()},
            )
        b.clear()
        s.clear()
        self.flushes += 1
        self.max_flush_s = max(self.max_flush_s, time.perf_counter() - t0)

    def close(self) -> None:
        """Flush, write everything out and detach the sink (idempotent)."""
        if self._closed:
            return
        self._guard(self.state.sample, self.state.last_t_s, force=True)  # the last changes
        self.flush()
        self._guard(self.rec.flush)
        self._guard(self.rec.disconnect)
        self._closed = True
        atexit.unregister(self._atexit)
        if self.send_errors:
            warnings.warn(f"rerun: {self.send_errors} send errors", RuntimeWarning, stacklevel=2)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _guard(self, fn: Any, *args: Any, **kwargs: Any) -> None:
        # Logging must never stop a run: count, warn once, carry on.
        try:
            fn(*args, **kwargs)
        except Exception as exc:
            if self.strict:
                raise
            self.send_errors += 1
            if self.send_errors == 1:
                warnings.warn(f"rerun logging failed: {exc!r}", RuntimeWarning, stacklevel=3)


# --------------------------------------------------------------------- benchmark
def bench_recorder(*, steps: int = 4000, decimation_3d: int = 4, flush_every: int = 500) -> dict:
    """Print and return the cost per `log_step` [us] with a save sink vs a no-op call.

    The inputs are a full controller step (xi, references, forces, torques,
    disturbance and every error norm), like `deploy.scenario.run_in_process`
    would pass. ``max_flush_ms`` is the longest single flush (the stall a
    loop sees every ``flush_every`` steps).
    """
    from bridge.robot_description import RobotDescription

    desc = RobotDescription.load()
    rng = np.random.default_rng(0)
    xi = np.tile(desc.initial_xi(), (steps, 1)) + 0.01 * rng.normal(size=(steps, 12))
    f = 6.0 + rng.normal(size=(steps, 8))
    tau = rng.normal(size=(steps, 6))
    d = rng.normal(size=(steps, 3))
    p = rng.normal(size=(steps, 3))

    def step_kwargs(k: int) -> dict:
        return dict(
            t_s=0.005 * k, xi=xi[k], p_e_d=p[k], rotor_forces_n=f[k], joint_torques_nm=tau[k],
            disturbance_n=d[k], ee_pos_err_m=0.01, ee_ori_err_rad=0.02, vehicle_pos_err_m=0.03,
            vehicle_att_err_rad=0.04, joint_err_rad=0.05, delta_hat_norm=1.0, status=0,
            saturated=False,
        )  # fmt: skip

    def noop(**_: Any) -> None:
        return None

    t0 = time.perf_counter()
    for k in range(steps):
        noop(**step_kwargs(k))
    t_noop = (time.perf_counter() - t0) / steps

    with tempfile.TemporaryDirectory() as tmp:
        rec = RunRecorder(
            sink=f"save={Path(tmp) / 'bench.rrd'}",
            recording_id=new_recording_id(),
            desc=desc,
            decimation_3d=decimation_3d,
            flush_every=flush_every,
        )
        t0 = time.perf_counter()
        for k in range(steps):
            rec.log_step(**step_kwargs(k))
        t_save = (time.perf_counter() - t0) / steps
        t0 = time.perf_counter()
        rec.close()
        t_close = time.perf_counter() - t0
        size = (Path(tmp) / "bench.rrd").stat().st_size
    out = {
        "noop_us_per_step": 1e6 * t_noop,
        "save_us_per_step": 1e6 * t_save,
        "max_flush_ms": 1e3 * rec.max_flush_s,
        "close_ms": 1e3 * t_close,
        "rrd_bytes_per_step": size / steps,
    }
    print(
        f"log_step, {steps} steps, 3D every {decimation_3d}, flush every {flush_every}: "
        f"no-op {out['noop_us_per_step']:.1f} us/step, save {out['save_us_per_step']:.1f} us/step "
        f"(longest flush {out['max_flush_ms']:.1f} ms, close {out['close_ms']:.0f} ms, "
        f"{out['rrd_bytes_per_step']:.0f} B/step)"
    )
    return out


if __name__ == "__main__":
    bench_recorder()
