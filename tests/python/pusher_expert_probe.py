"""A probe, not the expert: a scripted Pusher controller on our model (the object's mass restored,
spec §6), to find what a >= 85% expert needs before it is written in Rust.

Per step: choose one pushing face of the claw once per episode (the bar's inner side, or either
prong's outer side: the face whose IK residual over the pre-push point, the start, middle and end
of the push is least), re-aim the push direction d = (goal - object) / |goal - object| each step,
solve damped least squares IK for the face's point (its axis level, its normal's yaw along d, the
U's tilt weighted by LEVEL; pitch about the face's axis left free), and track the solution with a
torque-limited joint controller (the commanded joint speed min(w e, sqrt(2 a_brake e)) so that
clipping at +-2 never overshoots). Phases: approach the pre-push point behind the object (over it
at HOVER when the straight way passes within CLEAR of it), then push (target LEAD past the
object), hold still within STOP of the goal.

Measured on 2026-12-18 (this machine, seeds 1000-1029 of numpy's generator, Gymnasium's reset
distribution): 13-18 of 30 50-step episodes successful (mean distance over the last 10 steps
<= 0.08) over the settings tried, 45 of 100 (seeds 1000-1099) with the defaults below; the old Rust expert on the same model: 16% of 100-step tests.
Failures: the pre-push point out of reach near the robot's base (IK residual 0.03-0.3), the arm
sweeping the object while it approaches, and pushes that reach the goal only in the last steps.

Run: $(deploy/test-venv.sh) tests/python/pusher_expert_probe.py STEPS [key=value ...] [n=N]
"""
import sys

import mujoco
import numpy as np

m = mujoco.MjModel.from_xml_path("third_party/assets/awet/pusher_v5_restored.xml")
d = mujoco.MjData(m); scratch = mujoco.MjData(m)
tips = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tips_arm")
objb = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
goalb = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "goal")
lo, hi = m.jnt_range[:7, 0], m.jnt_range[:7, 1]

def reset(seed):
    rng = np.random.default_rng(seed)
    mujoco.mj_resetData(m, d)
    qpos = m.qpos0.copy()
    while True:
        c = np.array([rng.uniform(-0.3, 0), rng.uniform(-0.2, 0.2)])
        if np.linalg.norm(c) > 0.17: break
    qpos[-4:-2] = c; qpos[-2:] = 0
    qvel = rng.uniform(-0.005, 0.005, m.nv); qvel[-4:] = 0
    d.qpos[:] = qpos; d.qvel[:] = qvel
    mujoco.mj_forward(m, d)

def frame(dd):
    r = dd.xmat[tips].reshape(3, 3); return r[:, 0], r[:, 1], r[:, 2]

def hz(a):
    h = np.array([a[0], a[1], 0.0]); return h / max(np.linalg.norm(h), 1e-9)

SEEDS = [np.array(x, float) for x in [
    [0.0, 0.5, 1.4, -1.6, 0.0, -0.5, 0.0], [0.0, 0.5, -1.4, -1.6, 0.0, -0.5, 0.0],
    [0.0, 0.8, 0.0, -1.6, 0.0, -0.8, 0.0], [0.5, 0.6, 1.4, -1.6, 1.4, -0.5, -1.4],
    [-0.13, 0.53, -1.5, -1.79, -0.62, -0.21, 1.5], [-0.24, 0.46, -1.5, -1.17, -0.33, -0.46, 1.37],
    [-0.04, 0.65, -1.45, -1.23, -0.03, -0.18, 0.95], [0.3, 0.9, -1.0, -2.0, 0.5, -0.3, 0.5]]]
LEVEL = [0.0]
def ik2(q0, pl, a_l, n_l, target, dh, iters, w=0.2):
    q = q0.copy(); pe = ye = np.inf
    for _ in range(iters):
        scratch.qpos[:7] = q
        mujoco.mj_kinematics(m, scratch); mujoco.mj_comPos(m, scratch)
        R = scratch.xmat[tips].reshape(3, 3)
        p = scratch.xpos[tips] + R @ pl
        ep = target - p
        v = R @ a_l; n = R @ n_l; nh = hz(n)
        yaw = np.arctan2(np.cross(nh, dh)[2], nh @ dh)
        pe, ye = np.linalg.norm(ep), abs(yaw) + abs(v[2])
        az = R[:, 2]; tl = np.cross(az, [0, 0, 1.0])
        e = np.concatenate([ep, [-w * v[2], w * yaw], LEVEL[0] * tl[:2]])
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, scratch, jp, jr, p, tips)
        lev = v[1] * jr[0, :7] - v[0] * jr[1, :7]
        J = np.vstack([jp[:, :7], w * lev, w * jr[2, :7], LEVEL[0] * jr[:2, :7]])
        q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(7), e), lo, hi)
    return q, pe, ye
FACES = {"bar": (np.array([0.0, 0, 0]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0])),
         "right": (np.array([0.05, -0.1, 0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0])),
         "left": (np.array([0.05, 0.1, 0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))}
P2 = dict(standoff=0.06, lead=0.1, hover=0.12, near=0.05, lat=0.06, omega=12.0, iters=30, hslope=1.0, choose=1.0, abrake=0.4, kv=24.0, clear=0.1, freeze=0.05, stop=0.03, zoff=0.02, ztol=0.035, level=0.05)
for a in sys.argv[2:]:
    k, v = a.split("="); P2[k] = float(v)
LEVEL[0] = P2.get("level", 0.0)
def solve(warm, face, target, dh, iters):
    pl, al, nl = FACES[face]
    best = ik2(warm, pl, al, nl, target, dh, iters)
    if best[1] + 0.05 * best[2] > 0.01:
        for sd in SEEDS:
            c = ik2(sd, pl, al, nl, target, dh, 60)
            if c[1] + 0.05 * c[2] < best[1] + 0.05 * best[2] - 0.005: best = c
    return best
class Expert2:
    def __init__(s): s.last = None; s.phase = 0; s.face = None; s.dh = None
    def choose(s, obj, goal, dh):
        best = None
        for f in FACES:
            worst = 0
            for frac in (-1.0, 0.0, 0.5, 1.0):
                p = obj + frac * (goal - obj) - 0.07 * dh; p[2] = obj[2]
                if frac < 0: p = obj - (0.07 + P2["standoff"]) * dh
                c = min((ik2(sd, *FACES[f], p, dh, 60) for sd in SEEDS), key=lambda c: c[1] + 0.05*c[2])
                worst = max(worst, c[1] + 0.05 * c[2])
            if best is None or worst < best[0]: best = (worst, f)
        return best[1]
    def act(s):
        obj, goal = d.xpos[objb].copy(), d.xpos[goalb].copy(); obj[2] += P2["zoff"]; goal[2] = obj[2]
        g = goal[:2]-obj[:2]; gap = np.linalg.norm(g); dh = np.array([*(g/max(gap,1e-9)),0])
        if gap < P2["freeze"] and s.dh is not None: dh = s.dh
        s.dh = dh
        if s.face is None: s.face = s.choose(obj, goal, dh)
        pl, al, nl = FACES[s.face]
        R = d.xmat[tips].reshape(3,3); fp = d.xpos[tips] + R @ pl
        rel = obj - fp; along = rel @ dh; lat = abs(rel[0]*dh[1] - rel[1]*dh[0])
        pre = obj - (0.07 + P2["standoff"]) * dh
        if s.phase == 1 and not (0.0 < along < 0.12 and lat < P2["lat"] and abs(rel[2]) < 0.04): s.phase = 0
        if s.phase == 0 and np.linalg.norm((fp - pre)[:2]) < P2["near"] and abs(fp[2]-obj[2]) < P2['ztol']: s.phase = 1
        if gap < P2["stop"]:
            target = obj - (0.07 + 0.01) * dh
        elif s.phase == 1:
            target = obj - 0.07 * dh + dh * min(P2["lead"], gap)
        else:
            far = np.linalg.norm((fp - pre)[:2])
            # Does the straight way from the face to the pre-push point pass by the object?
            seg = (pre - fp)[:2]; L = np.linalg.norm(seg)
            t = np.clip(((obj - fp)[:2] @ seg) / max(L * L, 1e-9), 0, 1)
            clear = np.linalg.norm((fp[:2] + t * seg) - obj[:2])
            blocked = clear < P2["clear"] and far > P2["near"]
            target = pre + [0, 0, P2["hover"] if blocked else 0.0]
        q = d.qpos[:7].copy()
        qt, err, _ = solve(q if s.last is None else s.last, s.face, target, dh, int(P2["iters"]))
        s.last = qt
        M = np.zeros((m.nv, m.nv)); mujoco.mj_fullM(m, d, M)
        w = P2["omega"]; qd = d.qvel[:7]
        err = qt - q
        amax = P2["abrake"] * 2.0 / np.diag(M)[:7]
        vdes = np.sign(err) * np.minimum(w * np.abs(err), np.sqrt(2 * amax * np.abs(err)))
        tau = M[:7, :7] @ (P2["kv"] * (vdes - qd)) + m.dof_damping[:7] * qd
        return np.clip(tau, -2, 2)
def episode2(seed, steps, verbose=False):
    reset(seed); e = Expert2(); dist = []
    for k in range(steps):
        d.ctrl[:] = e.act()
        mujoco.mj_step(m, d, nstep=5)
        dist.append(np.linalg.norm(d.xpos[objb] - d.xpos[goalb]))
        if verbose and k % 3 == 0: print(k, e.face, e.phase, np.round(d.xpos[objb],3), round(dist[-1],3))
    return np.mean(dist[-10:]) <= 0.08, dist
if __name__ == "__main__":
    steps = int(sys.argv[1]); n = int(P2.get("n", 40)); ok = 0; fails = []
    if "trace" in P2: episode2(1000 + int(P2["trace"]), steps, True); sys.exit()
    for s in range(n):
        succ, dist = episode2(1000 + s, steps); ok += succ
        if not succ: fails.append((s, round(dist[-1], 3)))
    print(f"steps={steps} success {ok}/{n}", P2, "fails:", fails[:15])
