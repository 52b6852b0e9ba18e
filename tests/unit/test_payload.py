"""The unmodelled payload: a point mass on the last link, in the plant only."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from bridge.robot_description import GRAVITY_M_S2, DescriptionError
from controller.model import RobotModel
from deploy.cli import main
from deploy.run_config import RunConfig, RunConfigError
from deploy.sitl_config import SitlConfig
from plant.mjcf import Payload, generate_mjcf
from plant.node import PlantNode
from plant.node_config import PlantNodeConfig
from plant.physics import Plant

OFFSET_E_M = (0.02, -0.01, 0.05)


@pytest.fixture(scope="module")
def plants(desc):
    return Plant(desc), Plant(desc, payload=Payload(0.25, OFFSET_E_M))


def test_the_plant_weighs_the_payload_more_and_hovers_with_its_weight(desc, plants):
    bare, loaded = plants
    root = bare.model.body("vehicle").id
    assert bare.model.body_subtreemass[root] == pytest.approx(desc.total_mass_kg, abs=1e-12)
    assert loaded.model.body_subtreemass[root] - bare.model.body_subtreemass[root] == (
        pytest.approx(0.25, abs=1e-12)
    )
    # Level hover: the rotors (all along body z) carry the payload's weight on top.
    bare_f, loaded_f = bare.model.key("hover").ctrl, loaded.model.key("hover").ctrl
    assert loaded_f[:8].sum() - bare_f[:8].sum() == pytest.approx(0.25 * GRAVITY_M_S2, abs=1e-9)
    assert not np.allclose(loaded_f[8:], bare_f[8:])  # the joints hold its moment too


def test_the_payload_sits_at_its_offset_from_the_end_effector(plants):
    _, loaded = plants
    data = loaded.data
    mujoco.mj_kinematics(loaded.model, data)
    p_ee, R_WE = loaded.end_effector_pose()
    p_payload = data.xpos[loaded.model.body("payload").id]
    np.testing.assert_allclose(p_payload, p_ee + R_WE @ np.array(OFFSET_E_M), atol=1e-12)


def test_the_controller_model_stays_nominal(desc, plants):
    # The controller builds its model from the description alone: no payload in it.
    robot = RobotModel(desc)
    assert robot.total_mass_kg == pytest.approx(desc.total_mass_kg, abs=1e-12)
    g = robot.gravity(desc.initial_xi())
    assert g[2] == pytest.approx(desc.total_mass_kg * GRAVITY_M_S2, rel=1e-12)
    bare, _ = plants
    assert bare.model.key("hover").ctrl[:8].sum() == pytest.approx(g[2], rel=1e-12)


def test_no_payload_is_the_same_model_text(desc):
    assert generate_mjcf(desc, payload=Payload(0.0)) == generate_mjcf(desc)
    assert generate_mjcf(desc, payload=None) == generate_mjcf(desc)


@pytest.mark.parametrize(
    ("mass", "offset"), [(-0.1, (0, 0, 0)), (float("nan"), (0, 0, 0)), (0.1, (0, 0))]
)
def test_a_bad_payload_is_refused(mass, offset):
    with pytest.raises(DescriptionError, match="payload"):
        Payload(mass, offset)


def test_the_plant_process_and_sitl_take_it(desc, capsys):
    node = PlantNode(PlantNodeConfig(payload=Payload(0.1)), desc=desc)
    root = node.plant.model.body("vehicle").id
    assert node.plant.model.body_subtreemass[root] == pytest.approx(desc.total_mass_kg + 0.1)
    run = RunConfig().with_values({"payload_kg": 0.1, "payload_offset_m": (0.0, 0.0, 0.05)})
    cmd = SitlConfig(run=run).plant_command()
    i = cmd.index("--payload-kg")
    assert cmd[i : i + 6] == ["--payload-kg", "0.1", "--payload-offset", "0.0", "0.0", "0.05"]
    assert "--payload-kg" not in SitlConfig().plant_command()
    with pytest.raises(RunConfigError, match=r"plant\.payload_kg: must be >= 0"):
        RunConfig().with_values({"payload_kg": -1.0})
    assert main(["plant", "--payload-kg", "-1"]) == 2
    assert "payload mass must be" in capsys.readouterr().err
