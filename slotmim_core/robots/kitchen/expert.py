"""A scripted expert for the five Franka Kitchen tasks: damped-least-squares IK to waypoints at each handle.

The expert reads the simulator (privileged state: site poses, joint anchors), never pixels. Each task is a list
of phases; a phase names a target pose of the ``end_effector`` site (position and orientation, in the world) as a
function of the current state, a finger command (open or closed), and how many steps it lasts. At every step the
6-d pose error is mapped to a joint displacement by damped least squares on the site Jacobian (arm joints only),
capped per step, and sent as the velocity action that makes the environment's position target land there
(``action = (q_target - q_observed) / (2 rad/s x dt)``: the environment integrates velocities from the noisy
observed joint positions).

Motions (the gripper approaches along +y, towards the kitchen, fingers spread along x):

* ``knob1_on``: fingers around the knob's vertical bar, close, turn the hand about +y (the knob's axis);
* ``light_on``: fingertips right of the switch lever, push it to the left (-x);
* ``sdoor_open``: fingertips left of the sliding door's handle, push it to the right (+x);
* ``ldoor_open`` / ``micro_open``: fingers around the door's handle bar, close, carry the handle (and the hand's
  orientation) along the door's arc about its hinge axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .env import ROBOT_DOFS, KitchenEnv

ARM = 7
OPEN, CLOSED = 1.0, -1.0
MAX_JOINT_STEP = 0.16  # rad per step: the action bound (1) x 2 rad/s x 80 ms
DAMPING = 0.05
POSTURE_GAIN = 0.05
JOINT_COST = np.array([4.0, 1.0, 4.0, 1.0, 1.0, 1.0, 1.0])
KNOB_PITCH = -0.3
KNOB_GRIP_HEIGHT = 0.025
SLIDE_PUSH = 0.5  # m the fingertips push the sliding door's handle (Hu's goal needs > 0.374)
LDOOR_GRIP = -0.13  # m below the handle site: the lower end of the bar is within reach, its middle is not
# The microwave's handle is carried along the door's arc with the hand turning the other way (-0.8 rad per rad
# of door): turning with the door, the handle leaves the arm's reach past 0.45 rad; this way (the grip 12 cm
# above the handle site, nearer the shoulder, held by the fingertips) it stays within reach. The arc's poses run
# to -1.7 rad although Hu's region ends at -0.94: the door lags the poses, and poses further on keep the arm
# moving at full speed (the door ends at -1.2 to -1.36, inside Hu's region (-1.564, -0.936)).
MICRO_OPENED, MICRO_GRIP, MICRO_YAW = -1.7, 0.12, -0.8
MICRO_BACK = 0.06  # m: along the arc the fingertips, not the palm, hold the bar (6 cm more reach)
# rad: the hand settles in front of the handle before it goes in (with 0.15 it arrived ~3 cm to the side on half
# of the seeds, and a finger hit the bar)
MICRO_APPROACH_TOLERANCE = 0.06
# rad the hand turns about the knob's axis, in 4 poses: the knob lags the hand, and far-off poses keep the arm at
# full speed (the knob ends at -1.57 to -1.73, inside Hu's region < -1.335).
KNOB_TURN, KNOB_POSES = 3.0, 4
KNOB_APPROACH_TOLERANCE = 0.2, 0.08  # rad: before the knob, then at it (tighter ones cost ~3 steps Hu's rule needs)
SEGMENT, SEGMENT_ROT = 0.03, 0.2  # longest straight piece between two IK waypoints (m, rad)
ORIENTATION_WEIGHT = 0.3  # metres per radian in the IK error: position first


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


# The hand's working orientation: approach axis (site z) +y, site x up (+z), site y along +x.
FORWARD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]).T  # columns: site x, y, z in the world


def _orientation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Rotation vector (world frame) that takes ``current`` to ``target``."""
    r = target @ current.T
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    if angle < 1e-8:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


Pose = tuple[np.ndarray, np.ndarray]  # (position, rotation matrix)


@dataclass
class Phase:
    poses: list[Pose]  # end-effector poses to pass through, one after the other
    fingers: float
    steps: int  # at most this many steps per pose
    tolerance: float = 0.05  # rad: a pose is reached when every arm joint is this close to its IK solution


def solve_ik(env: KitchenEnv, pos: np.ndarray, rot: np.ndarray, q_start: np.ndarray,
             rest: np.ndarray | None = None, iterations: int = 300) -> np.ndarray:
    """Joint positions (arm only) putting the end-effector site at (pos, rot): damped least squares on a scratch
    copy of the state from ``q_start``, joint limits respected, a pull towards ``rest`` (default: ``q_start``, so
    consecutive waypoints stay in one arm configuration) in the null space."""
    import mujoco

    model = env.model
    data = mujoco.MjData(model)
    data.qpos[:] = env.data.qpos
    q = q_start.copy()
    low, high = model.jnt_range[:ARM, 0], model.jnt_range[:ARM, 1]
    site = model.site("end_effector").id
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    rest = q_start.copy() if rest is None else rest
    for _ in range(iterations):
        data.qpos[:ARM] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        jac = np.vstack([jacp[:, :ARM], jacr[:, :ARM]])
        err = np.concatenate([pos - data.site_xpos[site], _orientation_error(rot, data.site_xmat[site].reshape(3, 3))])
        if np.linalg.norm(err[:3]) < 1e-3 and np.linalg.norm(err[3:]) < 1e-2:
            break
        err[3:] *= ORIENTATION_WEIGHT
        jac[3:] *= ORIENTATION_WEIGHT
        # Joints pinned at a limit drop out (the others make up for them); the rest pose pulls in the null space.
        free = ~(((q <= low + 2e-3) & (jac.T @ err < 0)) | ((q >= high - 2e-3) & (jac.T @ err > 0)))
        # Weighted damped least squares: the shoulder's two vertical-ish joints (1 and 3) cost more, so a small
        # hand motion is not made of two large, opposite shoulder turns (the arm cannot make those in step).
        winv = 1.0 / JOINT_COST[free]
        jf = jac[:, free]
        pinv = (winv[:, None] * jf.T) @ np.linalg.inv((jf * winv) @ jf.T + DAMPING**2 * np.eye(6))
        dq = np.zeros(ARM)
        dq[free] = pinv @ err + (np.eye(int(free.sum())) - pinv @ jf) @ (POSTURE_GAIN * (rest - q)[free])
        q = np.clip(q + np.clip(dq, -0.2, 0.2), low + 1e-3, high - 1e-3)
    return q


class KitchenExpert:
    """``expert(env) -> action`` for one episode; make a new one (or call ``reset``) per episode.

    At the first step the whole motion is planned as joint-space waypoints (IK of each pose, each solution warm-
    starting the next); then every step drives the arm towards the current waypoint with the largest action that
    does not overshoot, the position target raised by the gravity sag (bias force / servo gain) so the servos
    settle on the waypoint."""

    def __init__(self, task: str):
        self.task = task
        self.reset()

    def reset(self) -> None:
        self.t = 0
        self.waypoints: list[tuple[np.ndarray, float, int, float]] | None = None
        self.index = 0
        self.since = 0

    def _plan(self, env: KitchenEnv) -> list[Phase]:
        task = self.task
        data = env.data

        def at(point, offset=(0, 0, 0), rot=FORWARD) -> Pose:
            return np.asarray(point) + np.asarray(offset, dtype=np.float64), rot

        if task == "knob1_on":
            # Fingers around the knob's vertical bar, closed, then the hand turned about +y, the knob's axis
            # (knob_Joint_1 turns about -y: negative angles). The hand is pitched down (the wrist's range).
            knob = data.site("knob1_site").xpos.copy()
            base = _rot([1, 0, 0], KNOB_PITCH) @ FORWARD
            # The fingertips reach ~4.5 cm past the end-effector site: the site stops 3.5 cm short of the bar's middle,
            # so the pads close on the bar in front of the knob's base disc.
            grip = np.array([0.0, -0.035, KNOB_GRIP_HEIGHT])
            turns = [at(knob, _rot([0, 1, 0], a) @ grip, _rot([0, 1, 0], a) @ base)
                     for a in np.linspace(0.3, KNOB_TURN, KNOB_POSES)]
            return [Phase([at(knob, grip + [0, -0.06, 0], base)], OPEN, 25, KNOB_APPROACH_TOLERANCE[0]),
                    Phase([at(knob, grip, base)], OPEN, 12, KNOB_APPROACH_TOLERANCE[1]),
                    Phase([at(knob, grip, base)], CLOSED, 2, 0.0),
                    Phase(turns, CLOSED, 2, 0.15)]
        if task == "light_on":
            lever = data.site("light_site").xpos.copy()
            # Pushed near its pivot (the lever turns about z), so a short stroke turns it a long way.
            return [Phase([at(lever, (0.07, -0.08, 0.0))], CLOSED, 25, 0.06),
                    Phase([at(lever, (0.06, 0.03, 0.0))], CLOSED, 8, 0.05),
                    Phase([at(lever, (x, 0.03, 0.0)) for x in np.linspace(0.03, -0.15, 7)], CLOSED, 3, 0.05)]
        if task == "sdoor_open":
            handle = data.site("slide_site").xpos.copy()
            return [Phase([at(handle, (-0.07, -0.10, 0))], CLOSED, 25, 0.05),
                    Phase([at(handle, (-0.07, 0.0, 0))], CLOSED, 8),
                    Phase([at(handle, (x, 0.0, 0)) for x in np.linspace(0.0, SLIDE_PUSH, 6)], CLOSED, 3)]
        if task in ("ldoor_open", "micro_open"):
            # (site, hinge, last angle of the arc, grip height above the site, hand yaw per door angle, waypoints)
            site, joint, opened, grip_height, yaw, count = {
                "ldoor_open": ("hinge_site1", "left_hinge_cabinet", -1.5, LDOOR_GRIP, 1.0, 13),
                "micro_open": ("microhandle_site", "microwave", MICRO_OPENED, MICRO_GRIP, MICRO_YAW, 8)}[task]
            handle = data.site(site).xpos + np.array([0.0, 0.0, grip_height])
            anchor, axis = data.joint(joint).xanchor.copy(), data.joint(joint).xaxis.copy()
            arc = []
            back = MICRO_BACK if task == "micro_open" else 0.0
            for angle in np.linspace(0, opened, count + 1)[1:]:
                rot = _rot(axis, yaw * angle) @ FORWARD
                arc.append((anchor + _rot(axis, angle) @ (handle - anchor) - back * rot[:, 2], rot))
            if task == "micro_open":  # looser tolerances at the handle: the door must be at -0.94 by step 44
                return [Phase([at(handle, (0, -0.10, 0))], OPEN, 25, MICRO_APPROACH_TOLERANCE),
                        Phase([at(handle, (0, 0.0, 0))], OPEN, 8, 0.08),
                        Phase([at(handle, (0, 0.0, 0))], CLOSED, 1, 0.0),
                        Phase(arc, CLOSED, 3, 0.05)]
            return [Phase([at(handle, (0, -0.10, 0))], OPEN, 25, 0.05),
                    Phase([at(handle, (0, 0.0, 0))], OPEN, 8),
                    Phase([at(handle, (0, 0.0, 0))], CLOSED, 2, 0.0),
                    Phase(arc, CLOSED, 3, 0.05)]
        raise ValueError(f"no scripted expert for kitchen task {task!r}")

    def _waypoints(self, env: KitchenEnv) -> list[tuple[np.ndarray, float, int, float]]:
        """IK solutions along the plan, straight lines in Cartesian space cut into pieces of at most
        ``SEGMENT`` m / ``SEGMENT_ROT`` rad where a phase begins (a joint-space step between distant poses can sweep
        the hand sideways); the poses inside a phase are already a path and are used as they are."""
        data = env.data
        q = data.qpos[:ARM].copy()
        rest = np.asarray(env.robot.init_qpos[:ARM], dtype=np.float64)  # the first waypoint: the kitchen's rest pose
        pos_prev = data.site("end_effector").xpos.copy()
        rot_prev = data.site("end_effector").xmat.reshape(3, 3).copy()
        out = []
        first = True
        for phase in self._plan(env):
            for n, (pos, rot) in enumerate(phase.poses):
                rotvec = _orientation_error(rot, rot_prev)
                pieces = 1 if first or n > 0 else max(1, int(np.ceil(max(np.linalg.norm(pos - pos_prev) / SEGMENT,
                                                                          np.linalg.norm(rotvec) / SEGMENT_ROT))))
                for k in range(1, pieces + 1):
                    f = k / pieces
                    angle = np.linalg.norm(rotvec)
                    r = rot if angle < 1e-9 else _rot(rotvec, f * angle) @ rot_prev
                    q = solve_ik(env, pos_prev + f * (pos - pos_prev), r, q, rest)
                    rest = None
                    final = k == pieces
                    piece_tol = 2 * phase.tolerance if phase.tolerance > 0 else 0.1
                    out.append((q, phase.fingers, phase.steps if final else 4, phase.tolerance if final else piece_tol))
                pos_prev, rot_prev, first = pos, rot, False
        return out

    def __call__(self, env: KitchenEnv) -> np.ndarray:
        if self.waypoints is None:
            self.waypoints = self._waypoints(env)
        q = env.data.qpos[:ARM]
        target, fingers, steps, tol = self.waypoints[self.index]
        reached = tol > 0 and np.max(np.abs(target - q)) < tol
        if self.index < len(self.waypoints) - 1 and (reached or self.since >= steps):
            self.index += 1
            self.since = 0
            target, fingers, steps, tol = self.waypoints[self.index]
        self.since += 1
        self.t += 1
        return self._action(env, target, fingers)

    def _action(self, env: KitchenEnv, target: np.ndarray, fingers: float) -> np.ndarray:
        model, data = env.model, env.data
        kp = model.actuator_gainprm[:ARM, 0]
        command = target + data.qfrc_bias[:ARM] / kp  # the servo settles where kp (ctrl - q) = bias
        action = np.zeros(ROBOT_DOFS)
        action[:ARM] = (command - env.observed_qpos[:ARM]) / (2.0 * env.dt)
        action[ARM:] = fingers
        return np.clip(action, -1.0, 1.0)


def _dls(jac: np.ndarray, err: np.ndarray) -> np.ndarray:
    return jac.T @ np.linalg.solve(jac @ jac.T + DAMPING**2 * np.eye(jac.shape[0]), err)


def run_expert(env: KitchenEnv, seed: int, horizon: int | None = None):
    """One expert episode, physics only: (actions horizon x 9, success flags horizon, robot states)."""
    horizon = horizon or env.spec.horizon
    expert = KitchenExpert(env.task)
    env.reset(seed)
    actions = np.zeros((horizon, ROBOT_DOFS), dtype=np.float32)
    success = np.zeros(horizon, dtype=bool)
    for t in range(horizon):
        actions[t] = expert(env)
        _, success[t] = env.step(actions[t])
    return actions, success
