"""The Franka Kitchen demonstrators' success rate per task (physics only, no rendering), under both rules.

    python benchmarks/bench_kitchen_experts.py [--episodes 50] [--planner-episodes 10] [--tasks micro_open,...]
                                               [--seed 0] [--stream eval] [--env-seeds 1000,1001] [--cache]
                                               [--processes 3]
    python benchmarks/bench_kitchen_experts.py --joint-speed     # the arm's top speeds under both action scales
    python benchmarks/bench_kitchen_experts.py --ldoor-reach     # how far ldoor_open's handle and door are in reach

Each task's demonstrator (`slotmim_core.robots.kitchen.DEMONSTRATORS`: the scripted IK expert, or the sampling-
based MPC planner) runs on episodes of the "eval" seed stream (the evaluation's; `--stream demo` gives the demo
catalog's attempts). Success = the flag set on more than 5 of the 50 steps (Hu et al.), with the flag from Hu's
test (mj_envs' `solved`: every object joint within 0.15 x its range of the goal) and from gymnasium-robotics'
rule (the element within 0.3 of its goal); `any` = the flag set on some step. Planned episodes cost about a
second of planning per step, so they get their own (smaller) episode count; `--cache` reuses (and stores)
them in the demo builder's episode cache; `--processes N` runs N episodes at once. Target: >= 90% per task under
Hu's test. Prints wall seconds per episode (measured here; a cached episode costs nothing) and the median
task-joint position at the last step.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def joint_speed() -> None:
    """Each arm joint driven at action +-1 (towards the middle of its range) for 6 steps from the start of seed 0:
    the mean |dq| per 80 ms step over steps 2-6, with gymnasium-robotics' action scale (2 rad/s) and Hu's (2 pi)."""
    import numpy as np

    from slotmim_core.robots.kitchen import KitchenEnv

    with KitchenEnv("micro_open") as env:
        for scale in (2.0, 2 * np.pi):
            speeds = []
            for j in range(7):
                env.reset(0)
                env.robot.act_rng = np.full(9, scale)  # the environment's velocity scale of an action of 1
                action = np.zeros(9)
                action[j] = 1.0 if env.data.qpos[j] < np.mean(env.model.jnt_range[j]) else -1.0
                steps = []
                for _ in range(6):
                    before = env.data.qpos[j]
                    env.step(action)
                    steps.append(abs(env.data.qpos[j] - before))
                speeds.append(np.mean(steps[1:]))
            print(f"scale {scale:.2f} rad/s: rad per step, joints 1-7: " + " ".join(f"{v:.3f}" for v in speeds))


def ldoor_reach() -> None:
    """From Hu's start (seed 1), inverse kinematics to the points ldoor_open's demonstrator must touch, the door
    turned to several angles: the handle bar's lower end (2 cm inside the fingers) and a point 6 cm behind the
    door's back face near its free edge; the best of 12 hand orientations (yaw 0.3-1.2 rad from +y, pitch
    -0.3..0.3). Prints the residual distance (m) and the largest joint change from the start (rad) per angle."""
    import mujoco
    import numpy as np

    from slotmim_core.robots.kitchen import KitchenEnv
    from slotmim_core.robots.kitchen.expert import FORWARD, _rot, solve_ik

    with KitchenEnv("ldoor_open") as env:
        env.reset(1)
        data, model = env.data, env.model
        anchor = data.joint("left_hinge_cabinet").xanchor.copy()
        bar = data.site("hinge_site1").xpos - anchor + np.array([0.0, 0.0, -0.13])  # the door's frame at 0 rad
        behind = np.array([0.35, 0.06, -0.13])
        q0 = data.qpos[:7].copy()
        scratch = mujoco.MjData(model)
        for label, point in (("handle bar, lower end", bar), ("behind the free edge", behind)):
            for angle in (0.0, -0.3, -0.5, -0.8, -1.0, -1.2):
                best = None
                for yaw in (0.3, 0.6, 0.9, 1.2):
                    for pitch in (-0.3, 0.0, 0.3):
                        rot = _rot([0, 0, 1], yaw) @ _rot([1, 0, 0], pitch) @ FORWARD
                        target = anchor + _rot([0, 0, 1], angle) @ point - 0.02 * rot[:, 2]
                        q = solve_ik(env, target, rot, q0, np.asarray(env.start_qpos[:7]), iterations=400)
                        scratch.qpos[:] = data.qpos
                        scratch.qpos[:7] = q
                        mujoco.mj_kinematics(model, scratch)
                        miss = float(np.linalg.norm(scratch.site("end_effector").xpos - target))
                        if best is None or miss < best[0]:
                            best = (miss, abs(float(q[0] - q0[0])), float(np.max(np.abs(q[1:4] - q0[1:4]))))
                print(f"{label:22s} door {angle:5.2f} rad: out of reach by {best[0]:.3f} m; joint 1 turns "
                      f"{best[1]:.2f} rad, joints 2-4 up to {best[2]:.2f}", flush=True)


def _episode(job: tuple) -> tuple[int, int, float]:
    """One demonstrator episode in a worker process: (Hu-solved steps, gymnasium-solved steps, final task joint)."""
    from slotmim_core.robots.kitchen import KitchenEnv, demonstrate  # as main() does: MuJoCo after MUJOCO_GL is set

    task, seed, cache = job
    with KitchenEnv(task) as env:
        episode = demonstrate(env, seed, cache=cache)
        final = float(episode.objects[-1][env.hu_success.task_index])  # before the last action
    return int(episode.success.sum()), int(episode.gymnasium.sum()), final


def main() -> None:
    import multiprocessing

    import numpy as np

    from slotmim_core.robots.kitchen import DEMONSTRATORS, TASKS, default_episode_cache, episode_seed

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=50, help="episodes per scripted task")
    parser.add_argument("--planner-episodes", type=int, default=10, help="episodes per planned task")
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stream", default="eval", choices=["eval", "demo"])
    parser.add_argument("--env-seeds", default="", help="comma-separated environment seeds to run instead of the "
                        "seed stream (e.g. 1000,1001: the episodes docs/kitchen.md quotes)")
    parser.add_argument("--joint-speed", action="store_true", help="only measure the arm's top joint speeds under "
                        "both action scales (docs/kitchen.md, 'Action scale')")
    parser.add_argument("--ldoor-reach", action="store_true", help="only measure how far ldoor_open's handle and "
                        "door are within the arm's reach at several door angles (docs/kitchen.md)")
    parser.add_argument("--cache", action="store_true", help="read/store planned episodes in the demo builder's "
                        "episode cache ($SLOTMIM_CACHE/kitchen-episodes): with --stream demo this plans the demo "
                        "catalog's attempts ahead of `builders build kitchen-demos`")
    parser.add_argument("--processes", type=int, default=1, help="episodes run in this many processes at once "
                        "(planned ones: about 20 s of CPU each)")
    args = parser.parse_args()
    if args.joint_speed:
        joint_speed()
        return
    if args.ldoor_reach:
        ldoor_reach()
        return
    cache = default_episode_cache() if args.cache else None
    print(f"{'task':11s} {'demonstrator':12s} {'hu >5':>6s} {'hu any':>6s} {'gym >5':>6s} {'gym any':>7s} "
          f"{'final joint':>11s} {'s/episode':>9s} {'episodes':>8s}", flush=True)
    rates = []
    for task in args.tasks.split(","):
        kind = DEMONSTRATORS[task]
        episodes = args.planner_episodes if kind == "planner" else args.episodes
        seeds = ([int(x) for x in args.env_seeds.split(",")] if args.env_seeds else
                 [episode_seed(args.seed, args.stream, task, i) for i in range(episodes)])
        episodes = len(seeds)
        hu, gym, final = [], [], []
        t0 = time.perf_counter()
        jobs = [(task, seed, cache) for seed in seeds]
        with multiprocessing.get_context("spawn").Pool(args.processes) if args.processes > 1 else \
                contextlib.nullcontext() as pool:
            for seed, (solved, gym_solved, last) in zip(seeds, pool.imap(_episode, jobs) if pool else
                                                         map(_episode, jobs)):
                if args.env_seeds or args.processes > 1:
                    print(f"  {task} seed {seed}: solved on {solved} steps (Hu), {gym_solved} (gymnasium)",
                          flush=True)
                hu.append(solved)
                gym.append(gym_solved)
                final.append(last)
        elapsed = (time.perf_counter() - t0) / episodes
        hu, gym = np.array(hu), np.array(gym)
        more = TASKS[task].success_steps
        rates.append(100 * np.mean(hu > more))
        print(f"{task:11s} {kind:12s} {rates[-1]:5.0f}% {100 * np.mean(hu > 0):5.0f}% "
              f"{100 * np.mean(gym > more):5.0f}% {100 * np.mean(gym > 0):6.0f}% {np.median(final):11.3f} "
              f"{elapsed:9.1f} {episodes:8d}", flush=True)
    where = "the --env-seeds given" if args.env_seeds else f"seed {args.seed}, stream {args.stream}"
    print(f"{'mean':11s} {'':12s} {np.mean(rates):5.1f}%   (Hu's test, more than 5 steps; {where})")


if __name__ == "__main__":
    main()
