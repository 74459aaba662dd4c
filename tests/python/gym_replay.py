"""Replays exact states and actions in Gymnasium's own environments.

Reads {"task": T, ["xml_file": F,] "cases": [{"state": {...}, "actions": [[...], ...]}, ...]} on stdin and prints
one JSON list per case: the observation after the state is set, then after every action.
"""
import json
import sys

import gymnasium as gym
import mujoco
import numpy as np

IDS = {
    "pendulum": "Pendulum-v1",
    "reacher": "Reacher-v5",
    "pusher": "Pusher-v5",
    "fetch_reach": "FetchReachDense-v4",
}


def patch_robotics_joint_helpers():
    """gymnasium-robotics 1.4.2 compares joint types with `in (mjJNT_HINGE, mjJNT_SLIDE)`, which is
    False under mujoco 3.17 (np.int32 vs enum); replace its four joint helpers with versions that
    compare as ints. Physics is unaffected."""
    from gymnasium_robotics.utils import mujoco_utils as mu

    def width(model, name, vel):
        joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert joint_id != -1, name
        kind = int(model.jnt_type[joint_id])
        if kind == int(mujoco.mjtJoint.mjJNT_FREE):
            n = 6 if vel else 7
        elif kind == int(mujoco.mjtJoint.mjJNT_BALL):
            n = 3 if vel else 4
        else:
            n = 1
        adr = (model.jnt_dofadr if vel else model.jnt_qposadr)[joint_id]
        return adr, adr + n

    def set_joint_qpos(model, data, name, value):
        a, b = width(model, name, False)
        data.qpos[a:b] = value

    def set_joint_qvel(model, data, name, value):
        a, b = width(model, name, True)
        data.qvel[a:b] = value

    def get_joint_qpos(model, data, name):
        a, b = width(model, name, False)
        return data.qpos[a:b].copy()

    def get_joint_qvel(model, data, name):
        a, b = width(model, name, True)
        return data.qvel[a:b].copy()

    mu.set_joint_qpos, mu.set_joint_qvel = set_joint_qpos, set_joint_qvel
    mu.get_joint_qpos, mu.get_joint_qvel = get_joint_qpos, get_joint_qvel


def observe(task, env, obs):
    if task == "fetch_reach":
        return np.concatenate([obs["observation"], obs["desired_goal"]]).tolist()
    return np.asarray(obs, dtype=np.float64).tolist()


def set_state(task, env, state):
    if task == "pendulum":
        env.state = np.array([state["theta"], state["theta_dot"]], dtype=np.float64)
        return env._get_obs()
    model, data = env.model, env.data
    mujoco.mj_resetData(model, data)
    data.qpos[:] = state["qpos"]
    data.qvel[:] = state["qvel"]
    if task == "fetch_reach":
        data.mocap_pos[0] = state["mocap_pos"]
        data.mocap_quat[0] = state["mocap_quat"]
        env.goal = np.array(state["goal"], dtype=np.float64)
    mujoco.mj_forward(model, data)
    return env._get_obs()


def main():
    request = json.load(sys.stdin)
    task = request["task"]
    if task == "fetch_reach":
        import gymnasium_robotics

        patch_robotics_joint_helpers()
        gym.register_envs(gymnasium_robotics)
    # Our Pusher runs on our model file (the object's mass restored, spec §6).
    kwargs = {"xml_file": request["xml_file"]} if "xml_file" in request else {}
    env = gym.make(IDS[task], **kwargs).unwrapped
    env.reset(seed=0)
    out = []
    for case in request["cases"]:
        env.reset(seed=0)
        trace = [observe(task, env, set_state(task, env, case["state"]))]
        for action in case["actions"]:
            obs, *_ = env.step(np.asarray(action, dtype=np.float64))
            trace.append(observe(task, env, obs))
        out.append(trace)
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
