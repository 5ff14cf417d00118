"""The grasp judge: a real grasp passes; a dropped, a tilted, a wrist-carried and a one-finger mug fail,
each with its own reason. One oracle grasp (one mug) is run; each test restores its end state and
changes it directly."""

import numpy as np
import pytest

from lyrn_runtime.kinematics import forward_kinematics
from lyrn_runtime.loop import LoopResult
from lyrn_runtime.objects import MUG
from lyrn_runtime.sim.gripper import FINGER_NAMES, PALM_BOTTOM
from lyrn_runtime.sim.judge import JudgeConfig, JudgeFailure, judge_grasp

END_STATE = JudgeConfig(hold_time=0.0)  # judge the state as set, without stepping the physics
GRASPED = LoopResult(status="converged", grasped=True, reach={"mug": 0})


@pytest.fixture(scope="module")
def grasped(scene):
    """The scene after one oracle reach, grasp, lift and the judge's hold; ``restore()`` returns to it."""
    from lyrn_runtime.run import run_sim

    d = run_sim(oracle=True, mugs=1, seed=3, scene=scene)
    state = scene.p.saveState(physicsClientId=scene.client)

    def restore():
        scene.p.restoreState(state, physicsClientId=scene.client)
        scene.gripper.open()  # the motor target is not part of a saved state

    return d, restore


def test_real_grasp_passes(grasped, scene):
    d, restore = grasped
    j = d["judge"]
    assert d["success"] and j["success"] and j["failures"] == [], j
    assert j["min_height_m"] >= 0.05 and j["max_tilt_deg"] < 5.0
    assert all(j["contacts"][f] >= 1 for f in FINGER_NAMES) and j["other_links"] == []
    assert j["samples"] == 26 and j["hold_s"] == pytest.approx(0.5)
    restore()
    again = judge_grasp(scene, GRASPED, scene.calib.table_height)  # another window of holding
    assert again["success"], again


def test_mug_teleported_back_to_the_table_fails_not_lifted_not_held(grasped, scene):
    _, restore = grasped
    restore()
    T = scene.mug_poses()[0]
    T[:3, :3], T[2, 3] = np.eye(3), scene.calib.table_height
    scene.move_mug(0, T)
    j = judge_grasp(scene, GRASPED, scene.calib.table_height, END_STATE)
    assert j["failures"] == [JudgeFailure.NOT_LIFTED, JudgeFailure.NOT_HELD], j
    assert j["min_height_m"] == pytest.approx(0.0, abs=1e-6)


def test_mug_dropped_by_closing_the_fingers_fails(grasped, scene):
    _, restore = grasped
    restore()
    scene.gripper.close()
    j = judge_grasp(scene, GRASPED, scene.calib.table_height)  # the mug falls during the hold window
    assert not j["success"]
    assert JudgeFailure.NOT_LIFTED in j["failures"] and JudgeFailure.NOT_HELD in j["failures"], j
    assert j["mug_height_m"] >= 0.05 and j["final_height_m"] < 0.01 and j["min_height_m"] < 0.01
    restore()


def test_mug_tilted_45_deg_in_the_fingers_fails_tilted(grasped, scene):
    """The wrist turned 45 deg with the mug moving rigidly with the flange: still lifted and held."""
    _, restore = grasped
    restore()
    q = scene.get_q()
    q2 = q.copy()
    q2[4] += np.radians(45.0)
    T = forward_kinematics(q2) @ np.linalg.inv(forward_kinematics(q)) @ scene.mug_poses()[0]
    scene.set_q(q2)
    scene.move_mug(0, T)
    j = judge_grasp(scene, GRASPED, scene.calib.table_height, END_STATE)
    assert j["failures"] == [JudgeFailure.TILTED], j
    assert j["max_tilt_deg"] == pytest.approx(45.0, abs=1.0)
    assert all(j["contacts"][f] >= 1 for f in FINGER_NAMES)


def test_mug_carried_on_the_palm_fails_not_held(grasped, scene):
    """Fingers closed in the cavity and the rim resting against the palm's lower face: lifted and upright,
    touched by the gripper, but not by the fingers."""
    _, restore = grasped
    restore()
    for j in scene.finger_joints:
        scene.p.resetJointState(scene.robot_id, j, 0.0, 0.0, physicsClientId=scene.client)
    palm_z = (forward_kinematics(scene.get_q()) @ np.array([0.0, 0.0, PALM_BOTTOM, 1.0]))[2]
    T = scene.mug_poses()[0]
    T[2, 3] += palm_z - (T[2, 3] + MUG.height) + 1e-5  # rim 10 um into the palm
    scene.move_mug(0, T)
    j = judge_grasp(scene, GRASPED, scene.calib.table_height, END_STATE)
    assert j["failures"] == [JudgeFailure.NOT_HELD], j
    assert j["contacts"] == dict.fromkeys(FINGER_NAMES, 0) and "gripper_palm" in j["other_links"]
    assert j["min_height_m"] >= 0.05


def test_mug_touching_one_finger_fails_not_held(grasped, scene):
    _, restore = grasped
    restore()
    scene.p.resetJointState(scene.robot_id, scene.finger_joints[1], 0.0, 0.0, physicsClientId=scene.client)
    j = judge_grasp(scene, GRASPED, scene.calib.table_height, END_STATE)
    assert j["failures"] == [JudgeFailure.NOT_HELD], j
    assert j["contacts"][FINGER_NAMES[0]] >= 1 and j["contacts"][FINGER_NAMES[1]] == 0


def test_no_convergence_no_grasp_no_mug(grasped, scene):
    _, restore = grasped
    restore()
    t0 = scene.time
    j = judge_grasp(scene, LoopResult(status="timeout", reach={"mug": 0}), scene.calib.table_height)
    assert j["failures"][:2] == [JudgeFailure.NOT_CONVERGED, JudgeFailure.NOT_GRASPED]
    assert j["samples"] == 1 and scene.time == t0  # no hold window without the grasp
    j = judge_grasp(scene, LoopResult(status="timeout"), scene.calib.table_height)
    assert j["failures"] == ["no_mug", "not_converged", "not_grasped"] and not j["success"]


@pytest.mark.parametrize(
    "field, value",
    [("min_lift", 0.0), ("min_lift", 0.5), ("max_tilt_deg", -1.0), ("max_tilt_deg", 91.0),
     ("hold_time", -0.1), ("sample_period", 0.0), ("contact_distance", 0.01), ("hold_time", True),
     ("min_lift", "0.05")],
)
def test_judge_config_rejects_out_of_range(field, value):
    with pytest.raises(ValueError, match=f"JudgeConfig.{field}"):
        JudgeConfig(**{field: value})
