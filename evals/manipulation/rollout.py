"""Evaluation episodes in parallel worker processes, and the success rules.

A :class:`RolloutPool` owns ``workers`` processes (spawned, so no GL or torch state is forked), each holding
``envs_per_worker`` environments of one task of a robot suite (:mod:`slotmim_core.robots`). Episodes run in
lockstep waves on the policy's clock: every policy step, each worker applies its environments' actions for
the task's ``action_repeat`` environment steps (the last decision of an episode gets what is left of the
horizon), renders their frames (with the demo catalog's camera and render settings) and passes them through
the demo frames' codec (:class:`evals.manipulation.frames.FrameCodec`); the main process batches all frames
through the frozen encoder and the policy on its device and sends the actions back. Workers import neither
torch nor the encoder. Frame t is the observation before action t, as in the demos. The scripted expert runs
inside the workers (an expert may read its environment's simulator state), physics only.

Episodes always run the full horizon and keep the success flag of every policy step (the flag after its last
environment step), so any success rule can be read off afterwards:

* ``more_than_N``  the flag is set on more than N policy steps (hu2023pre: N = 10 on Meta-World, 5 on
                   Kitchen; ``hu`` names the task's own N and is the default headline);
* ``any``          the flag is set at some policy step (Meta-World's usual rule; the one the demos are
                   selected by);
* ``final``        the flag is set after the last action (VC-1 / CortexBench).

A suite may define other success rules beside its default flag (an env's ``variant_flags()``, e.g. Kitchen's
"gymnasium" rule beside Hu's): :attr:`RolloutPool.variant_flags` keeps their flags of the last run, and
:func:`success_rates` names their rates ``<variant>:<rule>`` (``gymnasium:more_than_5``), stored beside the
default's in every result.

Evaluation episodes come from the "eval" seed stream (``episode_seed(seed, "eval", task, i)``), disjoint from
the demos' "demo" stream, and are the same for every evaluation, seed and encoder (common random numbers).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Optional

import numpy as np

from evals.errors import EvalInputError
from evals.manipulation.frames import FrameCodec
from slotmim_core.robots import TaskSpec, episode_seed, get_suite, policy_step, run_policy_episode, variant_flags
from slotmim_core.robots.rendering import RenderSettings, ensure_offscreen_gl

ActFn = Callable[[np.ndarray], np.ndarray]  # frames B x S x S x 3 uint8 (or states B x D) -> actions B x A


@dataclass(frozen=True)
class SuccessRule:
    kind: str  # "any", "final" or "more_than"
    min_steps: int = 0

    @classmethod
    def parse(cls, text: str, spec: Optional[TaskSpec] = None) -> "SuccessRule":
        """``any``, ``final``, ``more_than_N`` or ``hu`` (the task's own hu2023pre rule; needs ``spec``)."""
        text = text.strip().lower().replace("-", "_")
        if text in ("any", "final"):
            return cls(text)
        if text == "hu":
            return cls("more_than", spec.success_steps if spec is not None else 10)
        if text.startswith("more_than_") and text[len("more_than_"):].isdigit():
            return cls("more_than", int(text[len("more_than_"):]))
        raise EvalInputError(f"unknown success rule {text!r}; expected hu, any, final or more_than_N "
                             "(e.g. more_than_10)")

    @property
    def name(self) -> str:
        return f"more_than_{self.min_steps}" if self.kind == "more_than" else self.kind

    def describe(self) -> str:
        return {"any": "success flag set at any policy step of the horizon",
                "final": "success flag set after the last policy step of the horizon",
                "more_than": f"success flag set on more than {self.min_steps} policy steps of the horizon"}[self.kind]

    def __call__(self, success: np.ndarray) -> bool:
        success = np.asarray(success, dtype=bool)
        if self.kind == "any":
            return bool(success.any())
        if self.kind == "final":
            return bool(success[-1])
        return int(success.sum()) > self.min_steps


REPORTED_RULES = ("any", "final", "more_than_10")  # plus the task's own rule (see reported_rules)


def reported_rules(spec: Optional[TaskSpec] = None, headline: Optional[SuccessRule] = None) -> tuple[str, ...]:
    """The rules every result stores: any, final, more_than_10, the task's own, and the headline."""
    own = (f"more_than_{spec.success_steps}",) if spec is not None else ()
    return tuple(dict.fromkeys((*REPORTED_RULES, *own, *((headline.name,) if headline else ()))))


def success_rates(flags: np.ndarray, rules=REPORTED_RULES, variants: Optional[dict] = None) -> dict[str, float]:
    """Percent of episodes (rows of ``flags``, episodes x horizon) that succeed, per rule; with ``variants``
    (name -> flags of another success test), also ``<name>:<rule>`` for each of them."""
    out = {}
    for text in rules:
        rule = SuccessRule.parse(text)
        out[rule.name] = 100.0 * float(np.mean([rule(row) for row in flags])) if len(flags) else float("nan")
    for name, variant in (variants or {}).items():
        out.update({f"{name}:{k}": v for k, v in success_rates(variant, rules).items()})
    return out


def evaluation_seeds(task: str, count: int, seed: int = 0) -> list[int]:
    return [episode_seed(seed, "eval", task, i) for i in range(count)]


def default_workers() -> int:
    """One worker per core: the main process (encoder and policy) mostly waits while the workers render."""
    return max(1, os.cpu_count() or 1)


# ------------------------------------------------------------------------------------------ workers

def _worker(conn, spec: dict, render: dict, codec: tuple[int, int], img_size: int, num_envs: int,
            inputs: str = "frames") -> None:
    # One llvmpipe thread per worker: the parallelism comes from the processes.
    os.environ.setdefault("LP_NUM_THREADS", "1")

    ensure_offscreen_gl()
    envs = []
    try:
        task = TaskSpec(**spec)
        suite = get_suite(task.suite)
        settings = RenderSettings.from_dict(render)
        frame_codec = FrameCodec(*codec)
        # A state-based policy needs no frames: its environments are physics only.
        camera = task.camera if inputs == "frames" else None
        envs = [suite.make_env(task.name, camera, settings) for _ in range(num_envs)]
        conn.send(("ready", os.getpid()))
        active = envs

        def frames() -> np.ndarray:
            if inputs == "state":
                return np.stack([env.policy_state() for env in active])
            return np.stack([frame_codec.roundtrip(env.render(), img_size) for env in active])

        while True:
            command, payload = conn.recv()
            if command == "close":
                break
            if command == "reset":
                seeds, render_frames = payload
                active = envs[:len(seeds)]
                for env, s in zip(active, seeds):
                    env.reset(s)
                conn.send(("ok", (frames() if render_frames else None, None, None)))
            elif command == "step":
                actions, env_steps_left, render_frames = payload
                success = np.asarray([policy_step(env, a, task.action_repeat, env_steps_left)[1]
                                      for env, a in zip(active, actions)], dtype=bool)
                variants = [variant_flags(env) for env in active]
                variants = {k: np.asarray([v[k] for v in variants], dtype=bool) for k in variants[0]}
                conn.send(("ok", (frames() if render_frames else None, success, variants)))
            elif command == "expert":
                flags, variants = [], []
                for s in payload[0]:
                    expert = suite.make_expert(envs[0])
                    variants.append({})
                    flags.append(run_policy_episode(envs[0], lambda obs, _f: expert(obs), s, task,
                                                    variants=variants[-1])[1])
                variants = {k: np.stack([v[k] for v in variants]) for k in (variants[0] if variants else {})}
                conn.send(("ok", (None, np.stack(flags) if flags else np.zeros((0, task.policy_steps), bool),
                                  variants)))
            else:  # reported to the main process, which raises it (a protocol error, not a worker to keep)
                raise ValueError(f"unknown rollout command {command!r}")
    except (EOFError, KeyboardInterrupt):
        pass
    except BaseException:  # noqa: BLE001 - reported to the main process, which raises it
        try:
            conn.send(("error", traceback.format_exc()))
        except (OSError, BrokenPipeError):
            pass
    finally:
        for env in envs:
            env.close()
        conn.close()


class RolloutError(RuntimeError):
    """A rollout worker died or raised: the evaluation cannot go on (the CLI prints it as one line, exit 1)."""


class RolloutPool:
    """Worker processes stepping environments of one task; see the module docstring."""

    def __init__(self, spec: TaskSpec, render: RenderSettings, codec: FrameCodec, img_size: int,
                 workers: int = 0, envs_per_worker: int = 1, inputs: str = "frames"):
        if inputs not in ("frames", "state"):
            raise ValueError(f"inputs {inputs!r}: expected frames or state")
        self.spec, self.render, self.codec, self.img_size, self.inputs = spec, render, codec, img_size, inputs
        self.task, self.camera = spec.name, spec.camera
        self.num_workers = workers or default_workers()
        self.envs_per_worker = max(1, envs_per_worker)
        self.stats = {"episodes": 0, "policy_steps": 0, "env_s": 0.0, "policy_s": 0.0}
        self.variant_flags: dict[str, np.ndarray] = {}  # the other success rules' flags of the last run
        ctx = mp.get_context("spawn")
        self._procs, self._conns = [], []
        for _ in range(self.num_workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, daemon=True,
                               args=(child, spec.to_dict(), render.to_dict(), (codec.max_side, codec.quality),
                                     img_size, self.envs_per_worker, inputs))
            proc.start()
            child.close()
            self._procs.append(proc)
            self._conns.append(parent)
        try:
            for conn in self._conns:
                self._receive(conn)
        except BaseException:
            self.close()
            raise

    @property
    def slots(self) -> int:
        return self.num_workers * self.envs_per_worker

    def _receive(self, conn):
        try:
            status, payload = conn.recv()
        except (EOFError, OSError):
            raise RolloutError(f"a rollout worker for {self.task} died{self._exit_codes()}; no result was "
                               "written for this run") from None
        if status == "error":
            print(payload, file=sys.stderr, flush=True)  # the worker's traceback, for whoever debugs it
            last = payload.strip().splitlines()[-1] if payload.strip() else "an error"
            raise RolloutError(f"a rollout worker for {self.task} failed: {last} (traceback above); no result "
                               "was written for this run")
        return payload

    def _exit_codes(self) -> str:
        codes = []
        for proc in self._procs:
            proc.join(timeout=2)
            if proc.exitcode not in (None, 0):
                codes.append(f"pid {proc.pid} exit code {proc.exitcode}")
        return f" ({', '.join(codes)})" if codes else ""

    def _broadcast(self, command: str, chunks: list, *extra):
        used = [(conn, chunk) for conn, chunk in zip(self._conns, chunks) if len(chunk)]
        for conn, chunk in used:
            try:
                conn.send((command, (chunk, *extra)))
            except OSError:  # the worker is gone (a broken pipe)
                raise RolloutError(f"a rollout worker for {self.task} died{self._exit_codes()}; no result was "
                                   "written for this run") from None
        replies = [self._receive(conn) for conn, _ in used]
        frames = np.concatenate([r[0] for r in replies]) if replies[0][0] is not None else None
        success = np.concatenate([r[1] for r in replies]) if replies[0][1] is not None else None
        variants = ({k: np.concatenate([r[2][k] for r in replies]) for k in replies[0][2]}
                    if replies[0][2] is not None else None)
        return frames, success, variants

    def _chunks(self, items: list) -> tuple[list, np.ndarray]:
        """Contiguous chunks of ``items``, spread evenly over the workers, and their bounds."""
        sizes = [len(items[w::self.num_workers]) for w in range(self.num_workers)]
        bounds = np.cumsum([0] + sizes)
        return [items[bounds[w]:bounds[w + 1]] for w in range(self.num_workers)], bounds

    def run(self, act: ActFn, seeds: list[int]) -> np.ndarray:
        """Success flags (episodes x policy steps, bool) of one episode per seed; ``act`` maps the frames of
        all running episodes (their ``policy_state()`` vectors with ``inputs="state"``) to their actions."""
        spec = self.spec
        steps = spec.policy_steps
        flags = np.zeros((len(seeds), steps), dtype=bool)
        self.variant_flags = {}
        for start in range(0, len(seeds), self.slots):
            wave = list(seeds[start:start + self.slots])
            chunks, bounds = self._chunks(wave)
            t0 = time.perf_counter()
            images, _, _ = self._broadcast("reset", chunks, True)
            self.stats["env_s"] += time.perf_counter() - t0
            left = spec.horizon
            for t in range(steps):
                t0 = time.perf_counter()
                actions = np.asarray(act(images), dtype=np.float32).reshape(len(wave), -1)
                t1 = time.perf_counter()
                action_chunks = [actions[bounds[w]:bounds[w + 1]] for w in range(self.num_workers)]
                # No frame is needed after the last action.
                images, success, variants = self._broadcast("step", action_chunks, left, t < steps - 1)
                left -= min(spec.action_repeat, left)
                flags[start:start + len(wave), t] = success
                for name, flag in variants.items():
                    self.variant_flags.setdefault(name, np.zeros((len(seeds), steps), dtype=bool))[
                        start:start + len(wave), t] = flag
                self.stats["policy_s"] += t1 - t0
                self.stats["env_s"] += time.perf_counter() - t1
            self.stats["episodes"] += len(wave)
            self.stats["policy_steps"] += len(wave) * steps
        return flags

    def run_expert(self, seeds: list[int]) -> np.ndarray:
        """Success flags (episodes x policy steps) of the scripted expert on these seeds, physics only, in
        the workers, on the same clock as :meth:`run`."""
        chunks, _ = self._chunks(list(seeds))
        _, flags, self.variant_flags = self._broadcast("expert", chunks)
        return flags

    def close(self, timeout: float = 10) -> None:
        """Ask every worker to stop; one still running after `timeout` seconds is terminated."""
        for conn in self._conns:
            try:
                conn.send(("close", None))
            except (OSError, BrokenPipeError):
                pass
        for proc in self._procs:
            proc.join(timeout=timeout)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)
        for conn in self._conns:
            conn.close()
        self._procs, self._conns = [], []

    def __enter__(self) -> "RolloutPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
