"""A sampling-based model-predictive demonstrator for the Franka Kitchen tasks (physics only, no rendering).

At every policy step the planner copies the simulator's true state into scratch ``MjData`` and scores sampled
action sequences by simulating them (the cross-entropy method over a short horizon, the mean warm-started from
the last plan shifted by one step); the first action of the best sequence is sent to the real environment, and the
next step plans again from the state that resulted. Simulated steps apply an action exactly as the environment
does (``FrankaRobot.step``: velocity x 2, integrated from the joint positions over 80 ms into position targets,
40 physics steps), except that they start from the true joint positions where the environment starts from its
noisy observation of them; re-planning every step absorbs the difference.

Nothing is planned while the hand travels to the task. Unguided (``ldoor_open``), the hand goes to a pose 5 cm in
front of the interaction point, turned 0.5 rad towards the hinge (inverse kinematics once, then straight
joint-space motion at full speed, fingers open). Guided (:data:`GUIDED`: ``knob1_on``, ``micro_open``, whose
demonstrators are now the scripts alone), the scripted expert does the approach, and while planning its own
continuation over the horizon (simulated closed-loop on the scratch state) is one candidate and the centre of
the samples: the planner keeps what the script does well and speeds it up where it stalls.

The score of a simulated state is mj_envs' own dense reward made a cost (``kitchen_multitask_v2.py``: the goal
error of the task joint, and the distance from the end effector to the task's interaction point) plus a penalty
for moving any other object joint past half its tolerance (Hu's all-joints clause), and a small effort term. For
``ldoor_open`` the interaction point moves (:data:`DOORS`): the handle bar's lower end while the door is nearly
closed; once it is open past -0.55 rad, a point behind the door near its free edge (the handle is out of the
arm's reach there, the back face is not), so the arm pushes the door on from behind. A hand still in front of the
door then is scored by the way round the free edge (:data:`AROUND`: to a point beyond the edge, then to the push
point), not the straight line through the door, so the planner takes the hand round at once.

Planning is deterministic: the samples come from a generator seeded by (seed, step), so the same episode seed
gives the same actions, which the demo catalog stores (rounded to 6 decimals before they are sent, as the catalog
stores every action); a demo is replayed from those actions, never by planning again. :func:`demonstrate` runs
one episode and caches planned ones (:mod:`.demonstrators`).
"""

from __future__ import annotations

import copy

import numpy as np

from .env import ROBOT_DOFS, KitchenEnv
from .expert import FORWARD, MICRO_GRIP, OPEN, KitchenExpert, _rot, solve_ik

ARM = 7
HORIZON = 8  # simulated policy steps per plan
SAMPLES = 24  # action sequences per iteration
ITERATIONS = 2
GOAL_WEIGHT = 4.0
HU_FRACTION = 0.15  # mj_envs' tolerance (x range): the other objects are kept well inside it
# Tasks whose planner is guided by the scripted expert (its continuation the first candidate): the script gets
# the part there and stalls short of Hu's region; ldoor_open's script does not, so it is planned from scratch.
GUIDED = {"knob1_on": True, "micro_open": True, "ldoor_open": False}
GUIDED_SIGMA = 0.25
GUIDED_SAMPLES = 12
GUIDE_NEAR = 0.06  # m: the guided planner starts planning when the hand is this close to the interaction point
REACH_TOLERANCE = 0.08  # rad: the reach ends when every arm joint is this close to the reach pose
REACH_STEPS = 30  # ... or after this many steps
PRE_GRASP = 0.05  # m: the reach pose puts the end effector this far in front of the interaction point
# The reach pose's hand orientation: the gripper pointing at the kitchen (+y) turned 0.5 rad about the vertical
# towards the door's hinge: the left door's handle bar is then within reach (pointing along +y the pose stays
# short of it; `bench_kitchen_experts.py --ldoor-reach`), and the pull starts a few steps earlier.
REACH_YAW = 0.5
ELITES = 4
KNOT = 2  # a sampled action is held this many steps (smoother, fewer dimensions)
SIGMA = 0.6  # initial spread of the arm's actions (action units, [-1, 1])
# Hinged doors: (door body, task-joint angle past which the door is pushed from behind, offset of the handle
# point from the task's site (world), the point behind the door near its free edge in the door body's frame,
# whose origin is on the hinge axis). Past the switch the handle is out of the arm's reach, the back face is not.
DOORS = {
    "ldoor_open": ("hingeleftdoor", -0.55, (0.0, 0.0, -0.13), (0.33, 0.06, -0.13)),
    "micro_open": ("microdoorroot", -np.inf, (0.0, 0.0, MICRO_GRIP), (0.42, 0.05, 0.0)),  # never: pulled all the way
}
# The way round a hinged door's free edge, in the door body's frame: a hand still in front of the door (the handle's
# side, door-frame y below the plane) once the door is past its switch is scored by its distance to a point beyond
# the free edge plus that point's distance to the push point, so going round costs less at every step of the way.
# Scored by the straight distance, the planner kept pulling from the front, where the door moves ~0.03 rad a step
# (pushed from behind it moves ~0.2): 15 of the 30 demo attempts took 6-10 steps from -0.8 rad to Hu's region
# (-1.0145), the 4 misses among them. (edge point, plane y)
AROUND = {"ldoor_open": ((0.46, 0.03, -0.13), 0.03)}  # the panel's free edge is at x 0.377, its back face y 0.015
EFFORT = 0.002
OTHERS = 5.0  # weight of the other object joints' approach to the edge of their tolerance


class _Points:
    """Where mj_envs' approach term pulls the end effector, in a (possibly simulated) state; ids looked up once."""

    def __init__(self, env: KitchenEnv):
        model = env.model
        self.task, self.index = env.task, env.hu_index
        self.ee = model.site("end_effector").id
        self.site = model.site(env.spec.site).id
        self.door = self.around = None
        if env.task in DOORS:
            body, self.switch, handle, behind = DOORS[env.task]
            self.door, self.handle, self.behind = model.body(body).id, np.array(handle), np.array(behind)
        if env.task in AROUND:
            self.around = True
            edge, self.plane = AROUND[env.task]
            self.edge = np.array(edge)

    def __call__(self, data) -> np.ndarray:
        if self.door is None:
            return data.site_xpos[self.site]
        if data.qpos[self.index] <= self.switch:
            return data.xpos[self.door] + data.xmat[self.door].reshape(3, 3) @ self.behind
        return data.site_xpos[self.site] + self.handle

    def distance(self, data) -> float:
        """How far the end effector is from the point, round the door's free edge where it must go that way."""
        ee = data.site_xpos[self.ee]
        if self.around is None or data.qpos[self.index] > self.switch:
            return float(np.linalg.norm(self(data) - ee))
        local = data.xmat[self.door].reshape(3, 3).T @ (ee - data.xpos[self.door])
        if local[1] >= self.plane:  # behind the door already
            return float(np.linalg.norm(local - self.behind))
        return float(np.linalg.norm(local - self.edge) + np.linalg.norm(self.edge - self.behind))


class _SimView:
    """What the scripted expert reads of an environment, on the planner's scratch state (no observation noise)."""

    def __init__(self, env: KitchenEnv, model, data):
        self.task, self.model, self.data, self.dt, self.robot = env.task, model, data, env.dt, env.robot

    @property
    def observed_qpos(self) -> np.ndarray:
        return self.data.qpos[:ROBOT_DOFS]


class Planner:
    """``planner(env) -> action`` for one episode (make one per episode, after ``env.reset(seed)``); see the
    module docstring. With ``guided`` (:data:`GUIDED`), the scripted expert runs alongside: its own continuation
    over the horizon (simulated closed-loop on the scratch state) is a candidate and the centre of the first
    sampling round, so the planner does at least as well as the script by its score and improves on it where the
    script stalls; the reach is then the script's approach."""

    def __init__(self, env: KitchenEnv, seed: int, horizon: int = HORIZON, samples: int = SAMPLES,
                 iterations: int = ITERATIONS, guided: bool | None = None):
        import mujoco

        self.env, self.seed = env, int(seed)
        self.horizon, self.samples, self.iterations = horizon, samples, iterations
        self.model = env.model
        self.scratch = mujoco.MjData(self.model)
        robot = env.robot
        self.act_mid, self.act_rng = np.asarray(robot.act_mid, float), np.asarray(robot.act_rng, float)
        self.vel_bound, self.pos_bound = robot.robot_vel_bound[:ROBOT_DOFS], robot.robot_pos_bound[:ROBOT_DOFS]
        self.frame_skip = int(robot.frame_skip)
        self.mean = np.zeros((horizon, ROBOT_DOFS))
        self.t = 0
        self.reach: np.ndarray | None = None  # the reach pose's joint positions, solved at the first step
        self.reaching = True
        self.guided = GUIDED.get(env.task, False) if guided is None else guided
        if self.guided:  # the script's plan is a good centre: a smaller search around it
            self.samples, self.iterations = GUIDED_SAMPLES, 1
        self.expert = KitchenExpert(env.task) if self.guided else None
        self.view = _SimView(env, self.model, self.scratch)
        spec = env.spec
        self.goal = spec.hu_goal
        self.joint_range = float(np.ptp(self.model.jnt_range[self.model.joint(spec.hu_joint).id]))
        hu = env.hu_success
        self.others = np.arange(len(hu.goal)) != hu.task_index
        self.tolerance = HU_FRACTION * hu.ranges
        self.points = _Points(env)

    # -- simulation
    def _step(self, data, action: np.ndarray) -> None:
        import mujoco

        vel = np.clip(self.act_mid + np.clip(action, -1, 1) * self.act_rng, self.vel_bound[:, 0], self.vel_bound[:, 1])
        data.ctrl[:ROBOT_DOFS] = np.clip(data.qpos[:ROBOT_DOFS] + vel * self.env.dt, self.pos_bound[:, 0],
                                         self.pos_bound[:, 1])
        mujoco.mj_step(self.model, data, nstep=self.frame_skip)

    def _cost(self, data) -> float:
        # Positions as of the last physics step's start (mj_step computes them before integrating): 2 ms old.
        env = self.env
        goal = abs(data.qpos[env.hu_index] - self.goal) / self.joint_range
        approach = self.points.distance(data)
        objects = env.hu_success.joints(data.qpos)
        drift = np.abs(objects - env.hu_success.goal)[self.others] / self.tolerance[self.others]
        return GOAL_WEIGHT * goal + approach + OTHERS * float(np.sum(np.maximum(drift - 0.5, 0.0)))

    def _load(self, start) -> None:
        data = self.scratch
        for name in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat"):
            getattr(data, name)[:] = getattr(start, name)
        data.time = start.time

    def _rollout(self, start, actions: np.ndarray) -> float:
        self._load(start)
        total = 0.0
        for t, action in enumerate(actions):
            self._step(self.scratch, action)
            total += (1.0 + t / len(actions)) * self._cost(self.scratch)
        return total + EFFORT * float(np.sum(actions[:, :ARM] ** 2))

    def _guide(self, start) -> tuple[np.ndarray, float]:
        """The script's continuation over the horizon from ``start`` (closed loop on the scratch state), scored."""
        import mujoco

        self._load(start)
        mujoco.mj_forward(self.model, self.scratch)  # the bias forces the script's servo command reads
        expert = copy.copy(self.expert)
        actions = np.zeros((self.horizon, ROBOT_DOFS))
        total = 0.0
        for t in range(self.horizon):
            actions[t] = expert(self.view)
            self._step(self.scratch, actions[t])
            total += (1.0 + t / self.horizon) * self._cost(self.scratch)
        return actions, total + EFFORT * float(np.sum(actions[:, :ARM] ** 2))

    # -- reaching: no planning while the hand travels to the task (straight joint-space motion at full speed)
    def _reach_action(self, env: KitchenEnv) -> np.ndarray | None:
        data = env.data
        if self.guided:  # the script's approach, until its hand is near the interaction point
            near = np.linalg.norm(self.points(data) - data.site_xpos[self.points.ee]) < GUIDE_NEAR
            if near or abs(env.task_joint()) > 0.01:
                self.reaching = False
                return None
            return self.expert(env)
        if self.reach is None:
            rot = _rot([0.0, 0.0, 1.0], REACH_YAW) @ FORWARD
            self.reach = solve_ik(env, self.points(data) - PRE_GRASP * rot[:, 2], rot, data.qpos[:ARM].copy(),
                                  np.asarray(env.start_qpos[:ARM]))
        if self.t >= REACH_STEPS or np.max(np.abs(self.reach - data.qpos[:ARM])) < REACH_TOLERANCE:
            self.reaching = False
            return None
        kp = env.model.actuator_gainprm[:ARM, 0]
        command = self.reach + data.qfrc_bias[:ARM] / kp  # the servo settles where kp (ctrl - q) = bias
        action = np.full(ROBOT_DOFS, OPEN)
        action[:ARM] = (command - env.observed_qpos[:ARM]) / (2.0 * env.dt)
        return np.clip(action, -1.0, 1.0)

    # -- planning
    def __call__(self, env: KitchenEnv) -> np.ndarray:
        if self.reaching:
            action = self._reach_action(env)
            if action is not None:
                self.t += 1
                return np.round(action, 6)
        rng = np.random.default_rng([self.seed, self.t])
        knots = -(-self.horizon // KNOT)
        mean, sigma = self.mean.copy(), np.full((self.horizon, ROBOT_DOFS), SIGMA)
        sigma[:, ARM:] = 1.0
        best, best_cost = mean.copy(), self._rollout(env.data, mean)
        if self.guided:
            guide, guide_cost = self._guide(env.data)
            self.expert(env)  # the script's own bookkeeping (its waypoint) follows the real state
            mean, sigma = guide.copy(), np.full((self.horizon, ROBOT_DOFS), GUIDED_SIGMA)
            if guide_cost < best_cost:
                best, best_cost = guide, guide_cost
        for _ in range(self.iterations):
            noise = rng.standard_normal((self.samples, knots, ROBOT_DOFS)).repeat(KNOT, axis=1)[:, :self.horizon]
            plans = np.clip(mean + sigma * noise, -1.0, 1.0)
            plans[:, :, ARM + 1] = plans[:, :, ARM]  # both fingers get one command
            costs = np.array([self._rollout(env.data, p) for p in plans])
            order = np.argsort(costs)
            if costs[order[0]] < best_cost:
                best, best_cost = plans[order[0]].copy(), float(costs[order[0]])
            elite = plans[order[:ELITES]]
            mean, sigma = elite.mean(axis=0), np.maximum(elite.std(axis=0), 0.05)
        self.mean = np.concatenate([best[1:], best[-1:]])
        self.t += 1
        return np.round(best[0], 6)  # float64, rounded as the catalog stores it: a replay of the record is exact


def run_planner(env: KitchenEnv, seed: int, horizon: int | None = None, **kwargs):
    """One planned episode, physics only: (actions horizon x 9, success flags horizon, gymnasium flags)."""
    horizon = horizon or env.spec.horizon
    env.reset(seed)
    planner = Planner(env, seed, **kwargs)
    actions = np.zeros((horizon, ROBOT_DOFS), dtype=np.float32)
    success, gym = np.zeros(horizon, dtype=bool), np.zeros(horizon, dtype=bool)
    for t in range(horizon):
        actions[t] = planner(env)
        _, success[t] = env.step(actions[t])
        gym[t] = env.flags["gymnasium"]
    return actions, success, gym
