"""How fast can Pusher-v5's object be pushed at all, on MuJoCo 3.17?

The object weighs 7.9 mg, and MuJoCo sizes each contact's regularization by the bodies'
inverse weights, so contacts with it are very soft: the push force is about proportional to
the penetration depth. This script takes the arm's claw kinematically (its joint velocities
are set every physics step to move the claw in a straight line at speed V, the U horizontal),
starting with the object held in a corner of the claw, and reports how far the object moved
toward the goal after 2.5 s (a 50-step training episode) and 5 s (a 100-step test episode).

Run: $(deploy/test-venv.sh) tests/python/pusher_push_speed.py
"""
import sys

import mujoco
import numpy as np

ASSETS = "third_party/assets/gymnasium/pusher_v5.xml"
GOAL = np.array([0.45, -0.05])

m = mujoco.MjModel.from_xml_path(ASSETS)
d = mujoco.MjData(m)
tips = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tips_arm")
obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
goal = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "goal")
lo, hi = m.jnt_range[:7, 0], m.jnt_range[:7, 1]
SEEDS = [
    [0, 0.5, 1.4, -1.6, 0, -0.5, 0], [0, 0.5, -1.4, -1.6, 0, -0.5, 0], [0, 0.8, 0, -1.6, 0, -0.8, 0],
    [0.5, 0.6, 1.4, -1.6, 1.4, -0.5, -1.4], [0.3, 0.3, 0, -1.0, 0, -0.5, 0],
]


def claw_point(local):
    rot = d.xmat[tips].reshape(3, 3)
    return d.xpos[tips] + rot[:, 0] * local[0] + rot[:, 1] * local[1], rot


def ik(q, local, target, x_axis, iterations=300):
    """Damped least squares on position and full orientation, joints clamped to their ranges."""
    for _ in range(iterations):
        d.qpos[:7] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        p, rot = claw_point(local)
        e = np.concatenate([target - p, 0.15 * (np.cross(rot[:, 0], x_axis) + np.cross(rot[:, 2], [0, 0, 1]))])
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, jr, p, tips)
        j = np.vstack([jp[:, :7], 0.3 * jr[:, :7]])
        q = np.clip(q + j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(6), e), lo, hi)
    return q, np.linalg.norm(e[:3])


def push(obj_xy, speed, seconds, side=1):
    direction = (GOAL - obj_xy) / np.linalg.norm(GOAL - obj_xy)
    a = -side * np.pi / 4  # push direction on the corner's diagonal
    x_axis = np.array([np.cos(a) * direction[0] - np.sin(a) * direction[1],
                       np.sin(a) * direction[0] + np.cos(a) * direction[1], 0.0])
    corner = (0.10, -side * 0.03)
    mujoco.mj_resetData(m, d)
    d.qpos[7], d.qpos[8] = obj_xy[1] + 0.05, obj_xy[0] - 0.45
    q, err = min((ik(np.array(s, float), corner, np.array([*obj_xy, -0.275]), x_axis) for s in SEEDS),
                 key=lambda r: r[1])
    mujoco.mj_resetData(m, d)
    d.qpos[:7] = q
    d.qpos[7], d.qpos[8] = obj_xy[1] + 0.05, obj_xy[0] - 0.45
    mujoco.mj_forward(m, d)
    start = d.xpos[obj][:2].copy()
    for _ in range(int(round(seconds / m.opt.timestep))):
        p, _ = claw_point(corner)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, jr, p, tips)
        twist = np.array([direction[0] * speed, direction[1] * speed, 0, 0, 0, 0])
        d.qvel[:7] = np.linalg.lstsq(np.vstack([jp[:, :7], jr[:, :7]]), twist, rcond=None)[0]
        mujoco.mj_step(m, d)
    return float(np.dot(d.xpos[obj][:2] - start, direction)), err


def main():
    print(f"object mass {m.body_mass[obj]:.3g} kg; object and goal centres differ by "
          f"{abs(m.body_pos[obj][2] - m.body_pos[goal][2]):.3f} m in height, so a 3-D distance of "
          f"0.08 needs a planar distance of {np.sqrt(0.08**2 - (m.body_pos[obj][2] - m.body_pos[goal][2])**2):.3f}")
    print("object start        claw speed  pushed in 2.5 s  pushed in 5 s  (IK residual)")
    best = {2.5: 0.0, 5.0: 0.0}
    for obj_xy in [(0.45, -0.30), (0.30, -0.20), (0.60, -0.25)]:
        for speed in [0.04, 0.06, 0.08, 0.10]:
            short, err = push(np.array(obj_xy), speed, 2.5)
            long_, _ = push(np.array(obj_xy), speed, 5.0)
            best[2.5], best[5.0] = max(best[2.5], short), max(best[5.0], long_)
            print(f"{str(obj_xy):18}  {speed:9.2f}  {short:15.3f}  {long_:13.3f}  ({err:.3f})")
    print(f"farthest push: {best[2.5]:.3f} m in 2.5 s, {best[5.0]:.3f} m in 5 s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
