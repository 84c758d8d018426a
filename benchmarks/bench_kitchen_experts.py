"""The Franka Kitchen demonstrators' success rate per task (physics only, no rendering), under both rules.

    python benchmarks/bench_kitchen_experts.py [--episodes 50] [--planner-episodes 10] [--tasks micro_open,...]
                                               [--seed 0] [--stream eval]

Each task's demonstrator (`slotmim_data.robots.kitchen.DEMONSTRATORS`: the scripted IK expert, or the sampling-
based MPC planner) runs on episodes of the "eval" seed stream (the evaluation's; `--stream demo` gives the demo
catalog's attempts). Success = the flag set on more than 5 of the 50 steps (Hu et al.), with the flag from Hu's
test (mj_envs' `solved`: every object joint within 0.15 x its range of the goal) and from gymnasium-robotics'
rule (the element within 0.3 of its goal); `any` = the flag set on some step. Planned episodes cost about a
second of planning per step, so they get their own (smaller) episode count. Target: >= 90% per task under Hu's
test. Prints seconds per episode, measured here.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    import numpy as np

    from slotmim_data.robots.kitchen import DEMONSTRATORS, TASKS, KitchenEnv, episode_seed, make_demonstrator

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=50, help="episodes per scripted task")
    parser.add_argument("--planner-episodes", type=int, default=10, help="episodes per planned task")
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stream", default="eval", choices=["eval", "demo"])
    args = parser.parse_args()
    print(f"{'task':11s} {'demonstrator':12s} {'hu >5':>6s} {'hu any':>6s} {'gym >5':>6s} {'gym any':>7s} "
          f"{'final joint':>11s} {'s/episode':>9s} {'episodes':>8s}", flush=True)
    rates = []
    for task in args.tasks.split(","):
        kind = DEMONSTRATORS[task]
        episodes = args.planner_episodes if kind == "planner" else args.episodes
        hu, gym, final = [], [], []
        with KitchenEnv(task) as env:
            t0 = time.perf_counter()
            for i in range(episodes):
                seed = episode_seed(args.seed, args.stream, task, i)
                env.reset(seed)
                act = make_demonstrator(env, seed)
                flags = np.zeros((TASKS[task].horizon, 2), dtype=bool)
                for t in range(TASKS[task].horizon):
                    env.step(act(env))
                    flags[t] = env.flags["hu"], env.flags["gymnasium"]
                hu.append(int(flags[:, 0].sum()))
                gym.append(int(flags[:, 1].sum()))
                final.append(env.task_joint())
            elapsed = (time.perf_counter() - t0) / episodes
        hu, gym = np.array(hu), np.array(gym)
        more = TASKS[task].success_steps
        rates.append(100 * np.mean(hu > more))
        print(f"{task:11s} {kind:12s} {rates[-1]:5.0f}% {100 * np.mean(hu > 0):5.0f}% {100 * np.mean(gym > more):5.0f}% "
              f"{100 * np.mean(gym > 0):6.0f}% {np.median(final):11.3f} {elapsed:9.1f} {episodes:8d}", flush=True)
    print(f"{'mean':11s} {'':12s} {np.mean(rates):5.1f}%   (Hu's test, more than 5 steps; seed {args.seed}, "
          f"stream {args.stream})")


if __name__ == "__main__":
    main()
