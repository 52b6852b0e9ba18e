"""`amsitl bench integrators`: the reproduction's figures per integrator, and the step cost."""

from __future__ import annotations

import re

from deploy.cli import main


def test_bench_integrators_prints_the_table_and_the_step_costs(capsys) -> None:
    assert main(["bench", "integrators", "--duration", "0.2", "--seeds", "1"]) == 0
    out = capsys.readouterr().out
    assert "| law | seed | peak RK4 [cm] | peak implicit [cm] | RMS RK4 [cm] |" in out
    row = r"^\| (adaptive|model_based|pid) \| 0 \| n/a \| n/a \| [\d.]+ \| [\d.]+ \| ([\d.]+) \|$"
    rows = re.findall(row, out, re.M)
    assert [law for law, _ in rows] == ["adaptive", "model_based", "pid"]
    assert all(float(diff) < 5.0 for _, diff in rows)  # 0.2 s from the hover: close
    costs = re.findall(r"plant step, (RK4|implicit): ([\d.]+) us per simulated ms", out)
    assert [c[0] for c in costs] == ["RK4", "implicit"] and all(float(c[1]) > 0 for c in costs)


def test_every_command_refuses_an_unknown_integrator_with_exit_2(capsys, tmp_path) -> None:
    for argv in (
        ["plant", "--integrator", "rk45"],
        ["sitl", "--integrator", "rk45", "--out", str(tmp_path)],
        ["reproduce", "--integrator", "rk45", "--out", str(tmp_path / "r")],
    ):
        assert main(argv) == 2, argv
        assert "integrator must be one of implicit, implicitfast, RK4, Euler, got 'rk45'" in (
            capsys.readouterr().err
        )
    assert not (tmp_path / "r").exists()  # refused before anything is written


def test_the_plant_process_steps_with_the_integrator_it_is_given() -> None:
    import io

    import mujoco

    from plant.node import PlantNode
    from plant.node_config import PlantNodeConfig

    for name, enum in (("RK4", "mjINT_RK4"), ("implicit", "mjINT_IMPLICIT")):
        node = PlantNode(PlantNodeConfig(integrator=name), log=io.StringIO())
        assert node.plant.model.opt.integrator == getattr(mujoco.mjtIntegrator, enum)
