"""Franka Kitchen (gymnasium-robotics ``FrankaKitchen-v1``) with Hu et al.'s five single-task set-ups.

hu2023pre (PVM-Robotics ``suite/kitchen.py``) uses mj_envs' ``kitchen_<task>-v3`` environments: one element per
task, 50 steps, action repeat 1, 224x224 frames from the cameras ``left_cap2`` / ``right_cap2``, the arm's start
pose randomised and the kitchen fixed (their README: ``FIXED_ENTRY_POINT = RANDOM_ENTRY_POINT``), success = the
task solved on more than 5 steps. mj_envs cannot be installed here; gymnasium-robotics ships the same kitchen
model (the same bodies, joints and sites at the same places), so the tasks are rebuilt on it:

**Success (default: Hu's, mj_envs' ``solved``).** Each task is registered in mj_envs with one goal, the others
left where the kitchen starts, and a state is solved when *every* object joint mj_envs lists is within 0.15 x its
joint range of its goal (``kitchen_multitask_v2.py``, ``KitchenBase.get_reward_dict``; ranges from ``jnt_range``).
The object joints are mj_envs' 15: the four knobs, the light switch, the slide door, both hinge doors, the
microwave and the kettle's six (x, y, z, rx, ry, rz) joints; the burner and light-bulb slides are not among them.
In gymnasium-robotics' model the kettle has a free joint: its position is the three slides' value (mj_envs' slides
have ``ref`` = the start, so their qpos is a world coordinate) and its rotation is read as x-y-z angles (the
order of mj_envs' three hinges); their ranges are mj_envs' (3 m each, 6.28 rad each).

=============  =========================  =========  ============================  ================================
Hu's task      task joint (qpos index)    goal       solved (task joint alone)     gymnasium-robotics variant
=============  =========================  =========  ============================  ================================
knob1_on       knob_Joint_1 (9)           -1.57      < -1.3345                     (knob, burner) near (-0.88, -0.01)
light_on       light_switch (17)          -0.7       < -0.595                      (switch, bulb) near (-0.69, -0.05)
sdoor_open     slide_cabinet (19)         0.44       > 0.374                       door near 0.37
ldoor_open     left_hinge_cabinet (20)    -1.25      in (-1.4855, -1.0145)         (left, right) near (-1.45, 0)
micro_open     microwave (22)             -1.25      in (-1.5641, -0.9359)         door near -0.75
=============  =========================  =========  ============================  ================================

The gymnasium-robotics rule (``SUCCESS_VARIANT`` = "gymnasium") is kept as a named variant: the element's joints
within Euclidean distance 0.3 (``BONUS_THRESH``) of gymnasium-robotics' goal (knob1_on and ldoor_open, which have
no element there, get one built like its burner and hinge elements). Both flags are computed from the
simulator's joint positions (not the noisy observation) after every environment step; the rollouts store both.

mj_envs' "knob 1" is the body ``knob 1`` whose joint mj_envs calls ``knob1_joint`` (oven_body.xml, at
(-0.148, 0.22, 1.243) in the oven frame: the lower row, right of knob 2). gymnasium-robotics names the joint of
that same body ``knob_Joint_1``, coupled to ``bottom_right_burner``: qpos 9 and 10.

Cameras: mj_envs' ``left_cap2`` (at (-1.4, -1.0, 1.8), aimed at the body ``knob 1``) and ``right_cap2`` (at
(1.3, -0.7, 3.4), aimed at the body ``microwave``) are not in gymnasium-robotics' model, whose ``left_cap`` /
``right_cap`` sit elsewhere (docs/kitchen.md shows both). They are added to the loaded model through MuJoCo's
model editing (``mujoco.MjSpec``); the package's XML files are not touched. Frames are rendered with our own
``mujoco.Renderer`` (``slotmim_core.robots.rendering.Camera``, with the suites' shared ``RenderSettings``).

Start state (Hu's): mj_envs' rest keyframe (``franka_kitchen.xml`` key 1, which ``kitchen_multitask_v2.py``
loads as ``init_qpos``; :data:`REST_QPOS`), the task joint at 0 (the task's ``obj_init``), zero velocities, and
the nine arm and finger joints moved by ``0.05 * (u - 0.5) * (joint range)``, u uniform in [0, 1) per joint
(mj_envs' ``KitchenFrankaRandom.reset``), drawn from the episode seed; nothing else in the kitchen moves.
gymnasium-robotics' own start (``FrankaRobot.init_qpos``) is not used.

Actions are the environment's: 9 joint velocities in [-1, 1] (x 2 rad/s, or m/s for the fingers), turned into
position targets from the last (noisy) observed joint positions; one step is 40 physics steps of 2 ms (80 ms).
"""

from __future__ import annotations

import contextlib
import io
import warnings
from dataclasses import dataclass

import numpy as np

from slotmim_core.robots.protocol import RobotError, TaskProtocol, episode_seed  # noqa: F401 - episode_seed: the suites' one stream rule
from slotmim_core.robots.rendering import Camera, RenderSettings, ensure_offscreen_gl, subtree_geoms


class KitchenError(RobotError):
    """A Franka Kitchen setup problem (unknown task or camera): one line for a person."""


SUCCESS_THRESHOLD = 0.3  # gymnasium-robotics' BONUS_THRESH (the "gymnasium" variant)
HU_TOLERANCE = 0.15  # mj_envs: solved when every object joint is within this fraction of its range of the goal
SUCCESS_VARIANT = "gymnasium"  # the name the gymnasium-robotics rule's flags are stored under


@dataclass(frozen=True)
class KitchenTask(TaskProtocol):
    name: str  # Hu's name, e.g. "micro_open"
    hu_joint: str  # the task's joint (gymnasium-robotics' name of mj_envs' joint)
    hu_goal: float  # mj_envs' goal of that joint (relay_kitchen/__init__.py, kitchen_<task>-v3)
    joints: tuple[str, ...]  # joints of gymnasium-robotics' element (the "gymnasium" variant)
    goal: tuple[float, ...]  # gymnasium-robotics' goal of that element
    camera: str  # Hu's camera
    bodies: tuple[str, ...]  # the manipulated part: every geom in these bodies' subtrees (robot-objectness)
    site: str  # the interaction site the expert aims at
    gym_element: str | None  # gymnasium-robotics' name of the element, when it has one
    description: str
    horizon: int = 50  # environment steps (= policy steps: action repeat 1)
    action_repeat: int = 1
    success_steps: int = 5  # an episode succeeds when solved on more than this many policy steps (Hu)
    suite: str = "kitchen"


TASKS: dict[str, KitchenTask] = {t.name: t for t in (
    KitchenTask("knob1_on", "knob_Joint_1", -1.57, ("knob_Joint_1", "bottom_right_burner"), (-0.88, -0.01),
                "left_cap2", ("knob 1",), "knob1_site", None, "turn the lower right oven knob (mj_envs knob 1)"),
    KitchenTask("light_on", "light_switch", -0.7, ("light_switch", "light_joint"), (-0.69, -0.05), "right_cap2",
                ("lightswitchroot",), "light_site", "light switch", "flip the light switch on"),
    KitchenTask("sdoor_open", "slide_cabinet", 0.44, ("slide_cabinet",), (0.37,), "right_cap2", ("slidelink",),
                "slide_site", "slide cabinet", "slide the cabinet door open"),
    KitchenTask("ldoor_open", "left_hinge_cabinet", -1.25, ("left_hinge_cabinet", "right_hinge_cabinet"),
                (-1.45, 0.0), "left_cap2", ("hingeleftdoor",), "hinge_site1", None,
                "open the left door of the hinge cabinet"),
    KitchenTask("micro_open", "microwave", -1.25, ("microwave",), (-0.75,), "left_cap2", ("microdoorroot",),
                "microhandle_site", "microwave", "open the microwave door"),
)}

# mj_envs' object joints (KitchenFrankaFixed.OBJ_JNT_NAMES) by gymnasium-robotics' names; the kettle's six joints
# are read off its free joint (see kettle_coordinates).
OBJECT_JOINTS = ("knob_Joint_1", "knob_Joint_2", "knob_Joint_3", "knob_Joint_4", "light_switch", "slide_cabinet",
                 "left_hinge_cabinet", "right_hinge_cabinet", "microwave")
KETTLE_JOINT = "kettle"
# The kettle's goal = where mj_envs' model starts it (its slides' ref: -0.269, 0.35, 1.61523; hinges at 0), and
# the ranges of mj_envs' kettle joints (franka_kitchen.xml: x -1.25..1.75, y -1.5..1.5, z -0.1..2.9, +-3.14 rad).
KETTLE_GOAL = (-0.269, 0.35, 1.61523, 0.0, 0.0, 0.0)
KETTLE_RANGES = (3.0, 3.0, 3.0, 6.28, 6.28, 6.28)

# mj_envs' rest keyframe (relay_kitchen/assets/franka_kitchen.xml, key 1): the 9 robot dofs, then qpos 9-22 of the
# appliances (knobs and burners, light, slide door, hinge doors, microwave), then the kettle's 6 joints.
REST_QPOS = (0.101020992, -1.76349747, 1.88974607, -2.4766171, 0.325189114, 0.82909441, 1.62463629,
             0.039976038, 0.0399791002,
             2.45778156e-05, 2.95590127e-07, 2.4577741e-05, 2.95589217e-07, 2.4577741e-05, 2.95589217e-07,
             2.4577741e-05, 2.95589217e-07, 2.16196258e-05, 5.08073663e-06, 0.0, 0.0, 0.0, 0.0)
REST_KETTLE = (-0.268999994, 0.349999994, 1.61928391, 6.89039584e-19, -2.2612212e-05, -8.87580375e-19)


def _euler_xyz_to_quat(angles) -> np.ndarray:
    """Quaternion (w, x, y, z) of successive rotations about x, then the new y, then the new z."""
    out = np.array([1.0, 0.0, 0.0, 0.0])
    for axis, angle in zip(np.eye(3), angles):
        q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
        w1, v1, w2, v2 = out[0], out[1:], q[0], q[1:]
        out = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])
    return out


def kettle_coordinates(free_qpos: np.ndarray) -> np.ndarray:
    """mj_envs' six kettle joint values (x, y, z, rx, ry, rz) of a free joint's qpos (position, quaternion):
    the rotation read as successive x-y-z angles, the order of mj_envs' three hinges."""
    w, x, y, z = np.asarray(free_qpos[3:7], dtype=np.float64) / np.linalg.norm(free_qpos[3:7])
    r02 = 2 * (x * z + w * y)
    r12, r22 = 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)
    r01, r00 = 2 * (x * y - w * z), 1 - 2 * (y * y + z * z)
    return np.concatenate([free_qpos[:3], [np.arctan2(-r12, r22), np.arcsin(np.clip(r02, -1, 1)),
                                           np.arctan2(-r01, r00)]])


class HuSuccess:
    """mj_envs' ``solved`` for one task on gymnasium-robotics' model: every object joint within 0.15 x its range
    of its goal (the task joint's goal is the task's, the others' is where the kitchen starts)."""

    def __init__(self, model, task: KitchenTask):
        import mujoco

        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in OBJECT_JOINTS]
        self.qpos_index = np.array([model.jnt_qposadr[i] for i in ids])
        kettle = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, KETTLE_JOINT)
        self.kettle_adr = int(model.jnt_qposadr[kettle])
        goal = np.zeros(len(OBJECT_JOINTS))
        goal[OBJECT_JOINTS.index(task.hu_joint)] = task.hu_goal
        self.goal = np.concatenate([goal, KETTLE_GOAL])
        self.ranges = np.concatenate([model.jnt_range[ids, 1] - model.jnt_range[ids, 0], KETTLE_RANGES])
        self.task_index = OBJECT_JOINTS.index(task.hu_joint)

    def joints(self, qpos: np.ndarray) -> np.ndarray:
        """The 15 object joint values mj_envs reads (9 appliance joints, 6 kettle coordinates)."""
        return np.concatenate([qpos[self.qpos_index], kettle_coordinates(qpos[self.kettle_adr:self.kettle_adr + 7])])

    def __call__(self, qpos: np.ndarray) -> bool:
        return bool(np.all(np.abs(self.goal - self.joints(qpos)) < HU_TOLERANCE * self.ranges))


# Hu's cameras (mj_envs relay_kitchen/assets/franka_kitchen.xml): position, and the body they are aimed at.
EXTRA_CAMERAS = {
    "left_cap2": {"pos": (-1.4, -1.0, 1.8), "target": "knob 1"},
    "right_cap2": {"pos": (1.3, -0.7, 3.4), "target": "microwave"},
}
ROBOT_DOFS = 9
ARM_NOISE = 0.05  # fraction of each joint's range (mj_envs KitchenFrankaRandom)


def rest_qpos(model, task: KitchenTask) -> np.ndarray:
    """Hu's start before the arm noise: mj_envs' rest keyframe on gymnasium-robotics' model (the kettle's free
    joint from its six joint values), the task joint at 0 (mj_envs' ``obj_init``)."""
    import mujoco

    qpos = np.zeros(model.nq)
    qpos[:len(REST_QPOS)] = REST_QPOS
    kettle = int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, KETTLE_JOINT)])
    qpos[kettle:kettle + 3] = REST_KETTLE[:3]
    qpos[kettle + 3:kettle + 7] = _euler_xyz_to_quat(REST_KETTLE[3:])
    qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, task.hu_joint)]] = 0.0
    return qpos


def get_task(name: str) -> KitchenTask:
    if name not in TASKS:
        raise KitchenError(f"unknown Franka Kitchen task {name!r}; expected one of {', '.join(TASKS)}")
    return TASKS[name]


def versions() -> dict[str, str]:
    from importlib.metadata import version
    return {"gymnasium-robotics": version("gymnasium-robotics"), "mujoco": version("mujoco")}


def _model_with_cameras(xml_path: str):
    """The kitchen model compiled again with Hu's two cameras added (MjSpec; the XML files stay as they are)."""
    import mujoco

    spec = mujoco.MjSpec.from_file(xml_path)
    for name, cam in EXTRA_CAMERAS.items():
        spec.worldbody.add_camera(name=name, pos=list(cam["pos"]), mode=mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY,
                                  targetbody=cam["target"])
    return spec.compile()


class KitchenEnv:
    """One Franka Kitchen task: seeded episodes, our renderer, success from the simulator's joints.

    Close it (or use it as a context manager): an EGL context left to the interpreter's exit raises noise."""

    def __init__(self, task: str, camera: str | None = None, render: RenderSettings | None = None):
        ensure_offscreen_gl()
        import mujoco
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import gymnasium as gym
            with contextlib.redirect_stderr(io.StringIO()):  # its import prints a notice about Adroit envs
                import gymnasium_robotics
            gym.register_envs(gymnasium_robotics)
            self.spec = get_task(task)
            self.gym_env = gym.make("FrankaKitchen-v1", tasks_to_complete=[self.spec.gym_element or "microwave"],
                                    terminate_on_tasks_completed=False, remove_task_when_completed=False,
                                    max_episode_steps=10**6)
        self.kitchen = self.gym_env.unwrapped
        self.robot = self.kitchen.robot_env
        model = _model_with_cameras(self.robot.fullpath)
        # pragma below: only another gymnasium-robotics version's model can differ
        if model.nq != self.robot.model.nq or model.nbody != self.robot.model.nbody:  # pragma: no cover
            raise KitchenError("the kitchen model compiled with the added cameras differs from gymnasium-robotics' "
                               f"(nq {model.nq} vs {self.robot.model.nq}); check the gymnasium-robotics version")
        data = mujoco.MjData(model)
        # The environment keeps references to its model and data in two places; both now see the new model.
        self.robot.model, self.robot.data = model, data
        self.kitchen.model, self.kitchen.data = model, data
        self.robot.init_qvel = np.zeros(model.nv)
        self.model, self.data = model, data
        self.task = task
        self.dt = float(self.robot.dt)
        self.qpos_index = np.array([model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)]
                                    for j in self.spec.joints])
        self.goal = np.asarray(self.spec.goal, dtype=np.float64)
        self.hu_success = HuSuccess(model, self.spec)
        self.hu_index = int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT,
                                                                 self.spec.hu_joint)])
        self.start_qpos = rest_qpos(model, self.spec)
        self.flags = {"hu": False, SUCCESS_VARIANT: False}  # both rules' flags after the last step
        self.camera = camera
        self.render_settings = render or RenderSettings()
        self._cameras: dict[str, Camera] = {}
        if camera is not None:
            self._camera(camera)  # an unknown camera is a one-line error now, not at the first frame
        self.obs: np.ndarray | None = None
        self.episode = 0  # incremented by every reset (a stateful expert notices new episodes by it)
        self.seed: int | None = None  # the last episode's seed (a planner's samples are drawn from it)

    # -- episodes
    def reset(self, seed: int) -> np.ndarray:
        """Hu's start (the rest keyframe, the arm's joints moved by noise drawn from ``seed``); returns the 59-d
        observation."""
        self.kitchen.reset(seed=int(seed))  # seeds the environment's observation noise
        rng = np.random.default_rng(int(seed))
        qpos = self.start_qpos.copy()
        ranges = self.model.jnt_range[:ROBOT_DOFS]
        qpos[:ROBOT_DOFS] += ARM_NOISE * (rng.uniform(size=ROBOT_DOFS) - 0.5) * (ranges[:, 1] - ranges[:, 0])
        self.robot.set_state(qpos, np.zeros(self.model.nv))
        self.flags = self._flags()
        self.seed = int(seed)
        self.episode += 1
        self.obs = self._observe()
        return self.obs

    def _observe(self) -> np.ndarray:
        return np.asarray(self.kitchen._get_obs(self.robot._get_obs())["observation"], dtype=np.float32)

    @property
    def observed_qpos(self) -> np.ndarray:
        """The arm's joint positions as last observed (with the environment's noise): actions are relative to it."""
        return np.asarray(self.robot._last_robot_qpos, dtype=np.float64)

    def solved(self) -> bool:
        """Hu's rule (mj_envs' ``solved``) on the simulator's state now."""
        return self.hu_success(self.data.qpos)

    def solved_gymnasium(self) -> bool:
        """gymnasium-robotics' rule: the element's joints within 0.3 (Euclidean) of its goal."""
        return bool(np.linalg.norm(self.data.qpos[self.qpos_index] - self.goal) < SUCCESS_THRESHOLD)

    def _flags(self) -> dict[str, bool]:
        return {"hu": self.solved(), SUCCESS_VARIANT: self.solved_gymnasium()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """One environment step; the success flag is Hu's (``self.flags`` holds every variant's)."""
        obs, _, _, _, _ = self.kitchen.step(clip_action(action))
        self.obs = np.asarray(obs["observation"], dtype=np.float32)
        self.flags = self._flags()
        return self.obs, self.flags["hu"]

    def variant_flags(self) -> dict[str, bool]:
        """The other success rules' flags after the last step (suite interface: stored beside the default)."""
        return {k: v for k, v in self.flags.items() if k != "hu"}

    def task_joint(self) -> float:
        """The task joint's position (mj_envs' joint, the one Hu's goal is set for)."""
        return float(self.data.qpos[self.hu_index])

    def element_state(self) -> np.ndarray:
        return self.data.qpos[self.qpos_index].copy()

    def policy_state(self) -> np.ndarray:
        """The low-dimensional state a state-based policy sees: the 9 observed (noisy) arm and finger joint
        positions and mj_envs' 15 object joint values (``hand_jnt``, ``objs_jnt``)."""
        return np.concatenate([self.observed_qpos, self.object_state()]).astype(np.float32)

    def object_state(self) -> np.ndarray:
        """The 15 object joint values mj_envs observes (``objs_jnt``): appliances and the kettle's six."""
        return self.hu_success.joints(self.data.qpos)

    # -- pixels
    def _camera(self, name: str) -> Camera:
        if name not in self._cameras:
            self._cameras[name] = Camera(self.model, self.data, name, self.render_settings, where="the kitchen")
        return self._cameras[name]

    def render(self, camera: str | None = None) -> np.ndarray:
        """H x W x 3 uint8 RGB of the current state through ``camera`` (default: the environment's), upright."""
        if camera is None and self.camera is None:
            raise KitchenError(f"KitchenEnv({self.task}) was made without a camera; pass camera= to render")
        return self._camera(camera or self.camera).render()

    def segmentation(self) -> np.ndarray:
        """H x W int32 geom id per pixel (-1: no geom), from the same camera and scene as ``render()``."""
        return self._camera(self.camera).segmentation()

    def role_geoms(self) -> dict[str, np.ndarray]:
        """Geom ids of the manipulated part (role "object"): every geom in the task bodies' subtrees."""
        geoms = [subtree_geoms(self.model, body) for body in self.spec.bodies]
        if any(g.size == 0 for g in geoms):
            raise KitchenError(f"the kitchen model lacks a body of {self.spec.bodies} (task {self.task})")
        return {"object": np.unique(np.concatenate(geoms))}

    def role_mask(self) -> np.ndarray:
        """H x W uint8: 1 where the manipulated part is visible, 0 elsewhere (the pixels of ``render()``)."""
        if self.camera is None:
            raise KitchenError(f"KitchenEnv({self.task}) was made without a camera; pass camera= for masks")
        return self._camera(self.camera).role_mask(self.role_geoms())

    def close(self) -> None:
        for cam in self._cameras.values():
            cam.close()
        self._cameras.clear()
        self.gym_env.close()

    def __enter__(self) -> "KitchenEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def clip_action(action: np.ndarray) -> np.ndarray:
    """The action the environment executes (it clips to [-1, 1]); demos store, and rollouts send, clipped ones."""
    return np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
