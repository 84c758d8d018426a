"""micro_open's state oracle against two versions of the scripted expert (issue 22's "state-BC fails" on it).

The committed script (``orig``) carries the microwave's handle along the door's arc by waypoints it steps through
on a timer (3 steps a pose) while the door lags the poses, so its action is not a function of the state a policy
sees: near each switch the same state gets two different actions and a regression policy averages them (it slows
past about -0.8 rad and ends with too few solved steps). ``state-arc`` is the same script with the arc's target a
function of the door angle (the arc's joint waypoints interpolated at the door angle minus ``--lead`` rad) and the
arm at full speed along it. Physics only: the 25 demos are run from the demo stream's seeds (what the catalog
holds for ``orig``), the policy is the oracle's (``StatePolicy``, Adam 1e-3, batch 128) on ``policy_state()``,
and it is evaluated on the evaluation stream with Hu's rule (more than 5 solved steps of 50).

    python benchmarks/bench_micro_open_oracle.py --variant state-arc --lead 0.3 --train-seeds 0,1,2
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F

from evals.manipulation.policy import StatePolicy
from slotmim_core.robots.kitchen import KitchenEnv, episode_seed
from slotmim_core.robots.kitchen import expert as script

TASK = "micro_open"
ARC_POSES = 8  # the micro_open arc's poses in expert.py


class StateArcExpert(script.KitchenExpert):
    """The committed script up to the grasp; on the arc, the target is the door angle's point of the arc."""

    def __init__(self, lead: float, grasp_tolerance: float = 0.0):
        self.lead, self.grasp_tolerance = lead, grasp_tolerance
        super().__init__(TASK)

    def __call__(self, env: KitchenEnv) -> np.ndarray:
        if self.waypoints is None:
            self.waypoints = self._waypoints(env)
            self.arc0 = max(i for i, w in enumerate(self.waypoints) if w[3] == 0.0) + 1  # after the grasp
            pieces = len(self.waypoints) - self.arc0 - ARC_POSES + 1  # the first pose is cut into pieces
            step = script.MICRO_OPENED / ARC_POSES
            self.angles = np.array([step * k / pieces for k in range(1, pieces + 1)]
                                   + [step * k for k in range(2, ARC_POSES + 1)])
            self.qs = np.stack([w[0] for w in self.waypoints[self.arc0:]])
            if self.grasp_tolerance:  # the fingers close when the arm is this close to the handle's waypoint
                q, fingers, steps, _ = self.waypoints[self.arc0 - 2]
                self.waypoints[self.arc0 - 2] = (q, fingers, steps, self.grasp_tolerance)
        if self.index < self.arc0:
            return super().__call__(env)
        theta = np.clip(env.task_joint() - self.lead, script.MICRO_OPENED, 0.0)
        q = np.array([np.interp(-theta, -self.angles, self.qs[:, j]) for j in range(script.ARM)])
        action = self._action(env, q, script.CLOSED)
        action[:script.ARM] /= max(np.abs(action[:script.ARM]).max(), 1e-3)
        return action


def episode(env: KitchenEnv, seed: int, act) -> tuple[np.ndarray, np.ndarray, int]:
    env.reset(seed)
    states, actions, solved = [], [], 0
    for _ in range(env.spec.horizon):
        state = env.policy_state()
        action = act(env, state)
        states.append(state)
        actions.append(action)
        solved += bool(env.step(action)[1])
    return np.stack(states), np.stack(actions), solved


def make_expert(variant: str, lead: float, grasp_tolerance: float):
    return script.KitchenExpert(TASK) if variant == "orig" else StateArcExpert(lead, grasp_tolerance)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--variant", choices=("orig", "state-arc"), default="state-arc")
    parser.add_argument("--lead", type=float, default=0.3, help="rad of door angle the arc's target leads by")
    parser.add_argument("--grasp-tolerance", type=float, default=0.0,
                        help="state-arc: rad per joint at the handle before the fingers close (0: the script's)")
    parser.add_argument("--demos", type=int, default=25)
    parser.add_argument("--steps", default="1000,2000,3000,4000", help="training steps to evaluate at")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per point")
    parser.add_argument("--train-seeds", default="0")
    args = parser.parse_args()
    points = sorted(int(s) for s in args.steps.split(","))
    t0 = time.perf_counter()
    with KitchenEnv(TASK) as env:
        demos, attempt = [], 0
        while len(demos) < args.demos and attempt < 2 * args.demos:
            expert = make_expert(args.variant, args.lead, args.grasp_tolerance)
            x, a, solved = episode(env, episode_seed(0, "demo", TASK, attempt), lambda e, s: expert(e))
            attempt += 1
            if solved > 5:
                demos.append((x, a))
        actions = np.stack([a for _, a in demos])
        change = np.abs(np.diff(actions[:, :, :script.ARM], axis=1)).mean()
        grasp = args.grasp_tolerance or "as scripted"
        print(f"{args.variant} (lead {args.lead}, grasp tolerance {grasp}): {len(demos)} demos from {attempt} "
              "attempts, mean |a_t - a_t-1| "
              f"(arm) {change:.3f}")
        solved_eval = []
        for k in range(25):
            expert = make_expert(args.variant, args.lead, args.grasp_tolerance)
            solved_eval.append(episode(env, episode_seed(0, "eval", TASK, k), lambda e, s: expert(e))[2])
        print(f"  expert, 25 evaluation episodes: {sum(s > 5 for s in solved_eval)}/25 under Hu's rule, solved "
              f"steps {min(solved_eval)}-{max(solved_eval)}")
        x = torch.from_numpy(np.concatenate([s for s, _ in demos]).astype(np.float32))
        y = torch.from_numpy(np.concatenate([a for _, a in demos]).astype(np.float32))
        for train_seed in (int(s) for s in args.train_seeds.split(",")):
            torch.manual_seed(train_seed)
            policy = StatePolicy(x.mean(0), x.std(0), y.shape[1])
            optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
            generator = torch.Generator().manual_seed(train_seed)
            row = []
            for step in range(1, points[-1] + 1):
                index = torch.randint(len(x), (128,), generator=generator)
                loss = F.mse_loss(policy(x[index]), y[index])
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                if step in points:
                    policy.eval()

                    def act(e, s):
                        with torch.inference_mode():
                            return policy.act(torch.from_numpy(s)[None])[0].numpy()

                    solved = [episode(env, episode_seed(0, "eval", TASK, k), act)[2] for k in range(args.episodes)]
                    policy.train()
                    row.append(f"{step}: {sum(s > 5 for s in solved)}/{args.episodes} "
                               f"({sum(s == 0 for s in solved)} never solved)")
            print(f"  oracle, training seed {train_seed}: " + "; ".join(row), flush=True)
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
