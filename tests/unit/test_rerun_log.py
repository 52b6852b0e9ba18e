"""Rerun logging (bridge/rerun_*.py): sink specs, kinematics, and .rrd files read back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from bridge import rerun_scene as scene
from bridge.geometry import quat_wxyz_from_rotation, rotation_from_ypr
from bridge.rerun_log import RunRecorder
from bridge.rerun_sink import (
    DEFAULT_CONNECT_URL,
    RerunSinkError,
    SinkSpec,
    parse_sink,
    web_viewer_address,
)
from tests.support.rerun_rows import rows_per_entity
from tests.support.rerun_steps import DT_S, synthetic_step

N_STEPS = 400


@pytest.fixture(scope="module")
def synthetic_rrd(tmp_path_factory, desc) -> Path:
    """Given a 400-step synthetic run logged with the defaults, the saved file."""
    path = tmp_path_factory.mktemp("rerun") / "run.rrd"
    xi0 = desc.initial_xi()
    with RunRecorder(sink=f"save={path}", recording_id="test-run", desc=desc, strict=True) as rec:
        rec.log_desired_path(
            np.column_stack(
                (np.cos(np.r_[0:6:0.1]), np.sin(np.r_[0:6:0.1]), 0 * np.r_[0:6:0.1] + 1.5)
            )
        )
        for k in range(N_STEPS):
            rec.log_step(**synthetic_step(k, xi0))
    return path


# ----------------------------------------------------------------------- sink specs
@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("save=out/run.rrd", SinkSpec("save", path=Path("out/run.rrd"))),
        (" save = run.rrd ", SinkSpec("save", path=Path("run.rrd"))),
        ("spawn", SinkSpec("spawn")),
        ("connect", SinkSpec("connect", url=DEFAULT_CONNECT_URL)),
        (
            "connect=rerun+http://10.0.0.2:9877/proxy",
            SinkSpec("connect", url="rerun+http://10.0.0.2:9877/proxy"),
        ),
        ("web", SinkSpec("web")),
        ("web=8080", SinkSpec("web", web_port=8080)),
        ("web=8080:9999", SinkSpec("web", web_port=8080, grpc_port=9999)),
    ],
)
def test_parse_sink_accepts_every_documented_form(text: str, expected: SinkSpec) -> None:
    assert parse_sink(text) == expected
    assert parse_sink(str(expected)) == expected  # str() round-trips


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "unknown sink"),
        ("rrd=run.rrd", "unknown sink 'rrd'"),
        ("save", "save needs a file"),
        ("save=", "save needs a file"),
        ("save=run.txt", r"must end in \.rrd"),
        ("save=.rrd", r"must end in \.rrd"),
        ("spawn=1", "spawn takes no value"),
        ("connect=", "needs a URL"),
        ("connect=http://127.0.0.1:9876/proxy", "must start with one of"),
        ("connect=rerun+http://", "name a host"),
        ("web=", "needs WEB_PORT"),
        ("web=abc", "web port must be a number"),
        ("web=0", r"1\.\.65535"),
        ("web=8080:70000", r"1\.\.65535"),
        ("web=9000:9000", "must differ"),
    ],
)
def test_parse_sink_rejects_bad_specs_with_a_clear_message(text: str, match: str) -> None:
    with pytest.raises(RerunSinkError, match=match):
        parse_sink(text)
    assert issubclass(RerunSinkError, ValueError)


def test_each_process_gets_a_sink_it_can_open_alongside_the_others() -> None:
    assert parse_sink("save=out/run.rrd").for_process("plant").path == Path("out/run.plant.rrd")
    assert parse_sink("web=8080:9999").for_process("plant") == SinkSpec(
        "connect", url="rerun+http://127.0.0.1:9999/proxy"
    )
    assert parse_sink("spawn").for_process("controller").kind == "connect"
    connect = parse_sink("connect")
    assert connect.for_process("plant") == connect
    with pytest.raises(RerunSinkError, match="plain word"):
        connect.for_process("../x")
    assert web_viewer_address(parse_sink("web")) == (
        "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
    )


def test_spawn_without_a_display_fails_at_open_time(monkeypatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RerunSinkError, match="needs a display"):
        RunRecorder(sink="spawn", recording_id="x")


# ----------------------------------------------------------------------- geometry
def test_quaternions_match_the_scalar_reference_including_half_turns() -> None:
    rng = np.random.default_rng(1)
    ypr = rng.uniform(-np.pi, np.pi, (200, 3))
    ypr[:4] = [[np.pi, 0, 0], [0, 0, np.pi], [np.pi / 2, 0, np.pi], [0, 0, 0]]  # every branch
    R = np.stack([rotation_from_ypr(a) for a in ypr])
    assert np.allclose(scene.rotations_from_ypr(ypr), R, atol=1e-12)
    q = scene.quat_xyzw_from_rotations(R)
    ref = np.stack([quat_wxyz_from_rotation(r) for r in R])[:, [1, 2, 3, 0]]
    sign = np.sign(np.sum(q * ref, axis=1, keepdims=True))  # q and -q are one rotation
    assert np.allclose(q, sign * ref, atol=1e-9)


def test_arm_kinematics_agrees_with_pinocchio(desc, robot) -> None:
    rng = np.random.default_rng(2)
    xi = np.tile(desc.initial_xi(), (20, 1)) + rng.uniform(-1.0, 1.0, (20, 12))
    X_WB, X_WJ, X_WE = scene.ArmKinematics.from_description(desc).frames(xi)
    for k in range(len(xi)):
        p_e, R_e = robot.end_effector_pose(xi[k])
        assert np.allclose(X_WE[k, :3, 3], p_e, atol=1e-12)
        assert np.allclose(X_WE[k, :3, :3], R_e, atol=1e-12)
        assert np.allclose(X_WB[k, :3, :3], rotation_from_ypr(xi[k, 3:6]), atol=1e-12)
    assert X_WJ.shape == (20, 6, 4, 4)


def test_link_capsules_point_along_the_dh_segments(desc) -> None:
    kin = scene.ArmKinematics.from_description(desc)
    for i in range(6):
        segment = desc.dh_link_transform(i)[:3, 3]
        assert np.isclose(kin.link_lengths_m[i], np.linalg.norm(segment))
        if kin.link_lengths_m[i] > 0:
            assert np.allclose(kin.R_JC[i][:, 2] * kin.link_lengths_m[i], segment)


# ----------------------------------------------------------------------- recordings
def test_saved_run_has_every_entity_and_one_sample_per_step(synthetic_rrd: Path) -> None:
    store = RrdReader(synthetic_rrd).store()
    entities = set(store.schema().entity_paths())
    expected = {f"/{e}" for e, _ in scene.SCALAR_SERIES.values()} | {
        f"/{e}"
        for e in (
            scene.VEHICLE, scene.THRUST, scene.ARM, scene.EE, scene.EE_TRAIL, scene.EE_DESIRED,
            scene.EE_DESIRED_PATH, scene.DISTURBANCE, "world/vehicle/hub", "world/vehicle/rotors",
        )
    }  # fmt: skip
    assert expected <= entities
    rows = rows_per_entity(synthetic_rrd)
    for entity, _ in scene.SCALAR_SERIES.values():
        assert rows[f"/{entity}"] == N_STEPS, entity  # scalars at full rate
    n_3d = N_STEPS // 4  # default decimation_3d = 4
    for entity in (scene.VEHICLE, scene.ARM, scene.EE, scene.EE_TRAIL, scene.THRUST):
        assert rows[f"/{entity}"] == n_3d, entity


def test_saved_run_carries_the_recording_id_and_the_blueprint(synthetic_rrd: Path) -> None:
    reader = RrdReader(synthetic_rrd)
    assert [s.recording_id for s in reader.recordings()] == ["test-run"]
    assert reader.recordings()[0].application_id == "amsitl"
    assert len(reader.blueprints()) == 1


@pytest.mark.parametrize(("flush_every", "decimation_3d"), [(50, 4), (7, 3), (1, 1)])
def test_counts_do_not_depend_on_the_flush_blocks(
    tmp_path: Path, desc, flush_every: int, decimation_3d: int
) -> None:
    path = tmp_path / "blocks.rrd"
    xi0 = desc.initial_xi()
    with RunRecorder(
        sink=f"save={path}",
        recording_id="b",
        desc=desc,
        flush_every=flush_every,
        decimation_3d=decimation_3d,
        strict=True,
    ) as rec:
        for k in range(100):
            rec.log_step(**synthetic_step(k, xi0))
    rows = rows_per_entity(path)
    assert rows["/plots/thrust_n"] == 100
    assert rows["/world/arm"] == len(range(0, 100, decimation_3d))


def test_every_scalar_series_has_a_column_and_an_entity() -> None:
    from bridge.rerun_columns import SCALAR_WIDTHS

    assert set(SCALAR_WIDTHS) == set(scene.SCALAR_SERIES)
    for name, (_, names) in scene.SCALAR_SERIES.items():
        assert SCALAR_WIDTHS[name] == (1 if names is None else len(names))


def test_logging_neither_changes_nor_keeps_its_inputs(tmp_path: Path, desc) -> None:
    step = synthetic_step(3, desc.initial_xi())
    before = {k: np.array(v, copy=True) for k, v in step.items()}
    with RunRecorder(sink=f"save={tmp_path / 'a.rrd'}", recording_id="a", strict=True) as rec:
        rec.log_step(**step)
        for v in step.values():  # the caller reuses its buffers
            if isinstance(v, np.ndarray):
                v += 100.0
        buffered = rec._scalars.v[0, :8].copy()
    assert np.allclose(buffered, before["rotor_forces_n"])
    for k, v in step.items():
        expected = before[k] + 100.0 if isinstance(v, np.ndarray) else before[k]
        assert np.array_equal(np.asarray(v), expected), k


def test_missing_series_are_not_logged_at_all(tmp_path: Path) -> None:
    path = tmp_path / "partial.rrd"
    with RunRecorder(sink=f"save={path}", recording_id="p", strict=True) as rec:
        for k in range(10):
            rec.log_step(
                t_s=k * DT_S, rotor_forces_n=np.ones(8), ee_pos_err_m=None if k % 2 else 0.1
            )
    rows = rows_per_entity(path)
    assert rows["/plots/thrust_n"] == 10
    assert rows["/plots/ee_error/position_m"] == 5
    assert "/plots/adaptive/delta_hat_norm" not in rows
    assert "/world/vehicle" not in rows


def test_a_failing_sink_is_counted_and_never_raised(tmp_path: Path, monkeypatch) -> None:
    rec = RunRecorder(sink=f"save={tmp_path / 'f.rrd'}", recording_id="f", flush_every=5)

    def broken(*args, **kwargs):
        raise RuntimeError("viewer gone")

    monkeypatch.setattr(rec.rec, "send_columns", broken)
    with pytest.warns(RuntimeWarning, match="viewer gone"):
        for k in range(10):
            rec.log_step(t_s=k * DT_S, ee_pos_err_m=0.1)
    assert rec.send_errors == 2
    monkeypatch.undo()
    with pytest.warns(RuntimeWarning, match="2 send errors"):
        rec.close()


def test_recorder_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="decimation_3d"):
        RunRecorder(sink="save=x.rrd", recording_id="x", decimation_3d=0)
    with pytest.raises(RerunSinkError):
        RunRecorder(sink="bogus", recording_id="x")
    assert not Path("x.rrd").exists()  # checked before anything is opened
