"""Meta-World benchmark: render throughput of the chosen settings vs MuJoCo's defaults, the cpu-smoke wall time,
and an estimate for the `paper` preset on a GPU machine.

    python benchmarks/bench_metaworld.py                  # all three (cpu-smoke takes a few minutes)
    python benchmarks/bench_metaworld.py --skip-smoke     # render figures and the estimate only
    python benchmarks/bench_metaworld.py --frames 100 --gpu-img-per-s 3000 --cores 16

Figures:

1. frames rendered per second per core (CPU time of the process, one llvmpipe thread), measured alternately
   on the same states of an expert episode: the baseline is a native 224x224 render with shadows,
   reflections and multisampling off (``RenderSettings()``); against it hu2023pre's frames (rendered at
   640x480, resized to 224x224: ``RenderSettings(640, 480, resize=224)``, the recipe's default) and MuJoCo's
   defaults at 224 (shadows, reflections, 4x MSAA); ratios. Also the cost of one policy step of a rollout
   environment (2 physics steps of the action repeat + one render + the demo codec).
2. cpu-smoke: ``slotmim-eval manipulation --preset cpu-smoke`` end to end in a fresh folder (the demo catalog
   is built first: 5 demos at 224 px), wall time and its parts.
3. paper on a GPU machine: a model of the protocol's work (demo build, demo tokens, 24 BC runs of 20,000
   steps, 24 x 20 evaluations of 50 rollouts) from the environment cost measured in 1., with the GPU
   throughputs as stated, adjustable assumptions.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "1")  # one rasteriser thread: per-core figures
os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


from evals.manipulation.frames import FrameCodec  # noqa: E402
from slotmim_core.robots import episode_seed  # noqa: E402
from slotmim_core.robots.metaworld import MetaWorldEnv, RenderSettings, expert_policy  # noqa: E402

PAPER_TASKS = {"hammer-v3": 125, "door-open-v3": 125, "drawer-close-v3": 125, "button-press-topdown-v3": 125,
               "window-close-v3": 125, "coffee-pull-v3": 125, "bin-picking-v3": 175, "lever-pull-v3": 175}


ACTION_REPEAT = 2
SETTINGS = ("native-224", "hu-640x480-224", "mujoco-defaults")


def render_figures(task: str, camera: str, frames: int, rounds: int = 2) -> dict:
    settings = {"native-224": RenderSettings(224, 224), "hu-640x480-224": RenderSettings(640, 480, resize=224),
                "mujoco-defaults": RenderSettings.mujoco_defaults(224, 224)}
    envs = {name: MetaWorldEnv(task, camera, s) for name, s in settings.items()}
    expert = expert_policy(task)
    cpu = {name: 0.0 for name in settings}
    wall = {name: 0.0 for name in settings}
    count = {name: 0 for name in settings}
    physics_cpu = codec_cpu = 0.0
    steps = 0
    codec = FrameCodec()
    for env in envs.values():
        env.reset(episode_seed(0, "bench", task, 0))
        env.render()  # shader compilation and buffers: not part of the steady state
    for _ in range(rounds):
        obs = {name: env.reset(episode_seed(0, "bench", task, 0)) for name, env in envs.items()}
        for _ in range(frames // rounds):
            for name, env in envs.items():
                t0, w0 = time.process_time(), time.perf_counter()
                frame = env.render()
                cpu[name] += time.process_time() - t0
                wall[name] += time.perf_counter() - w0
                count[name] += 1
                t0 = time.process_time()
                obs[name], _ = env.step(expert(obs[name]))
                physics_cpu += time.process_time() - t0
                steps += 1
                if name == "hu-640x480-224":
                    t0 = time.process_time()
                    codec.roundtrip(frame, 224)
                    codec_cpu += time.process_time() - t0
    for env in envs.values():
        env.close()
    out = {name: {"cpu_ms": 1000 * cpu[name] / count[name], "wall_ms": 1000 * wall[name] / count[name],
                  "frames_per_s_per_core": count[name] / cpu[name]} for name in settings}
    base = out["native-224"]["frames_per_s_per_core"]
    out["ratios"] = {name: out[name]["frames_per_s_per_core"] / base for name in settings}
    out["physics_ms"] = 1000 * physics_cpu / steps
    out["codec_ms"] = 1000 * codec_cpu / count["hu-640x480-224"]
    out["env_step_ms"] = out["hu-640x480-224"]["cpu_ms"] + ACTION_REPEAT * out["physics_ms"] + out["codec_ms"]
    return out


def run_smoke(threads: int | None) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-metaworld-") as tmp:
        tmp = Path(tmp)
        env = {**os.environ, "SLOTMIM_CATALOGS": str(tmp / "catalogs"), "SLOTMIM_CACHE": str(tmp / "cache")}
        cmd = [str(Path(sys.executable).parent / "slotmim-eval"), "manipulation", "--preset", "cpu-smoke",
               "--suite", "metaworld", "--out", str(tmp / "runs")]
        if threads:
            cmd += ["--threads", str(threads)]
        start = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        seconds = time.perf_counter() - start
        if proc.returncode != 0:
            raise SystemExit(f"cpu-smoke failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
        build = json.loads((tmp / "catalogs" / "metaworld-demos-smoke" / "build.json").read_text())
        summary = json.loads(next((tmp / "runs").rglob("summary.json")).read_text())
        result = json.loads(next((tmp / "runs").rglob("seed0.json")).read_text())
    return {"wall_s": seconds, "build_s": build["timings"]["total_s"], "frames": build["images"],
            "eval_total_s": summary["total_s"], "timings": summary["timings"],
            "run_seconds": result["details"]["seconds"], "tail": proc.stdout.strip().splitlines()[-1]}


def paper_estimate(env_step_ms: float, cores: int, gpu_img_per_s: float, bc_step_ms: float,
                   episodes: int = 50, evaluations: int = 20, seeds: int = 3, demos: int = 25) -> dict:
    """Seconds of each stage of the paper preset on one GPU + `cores` CPU cores (see the module docstring)."""
    horizon_sum = sum(-(-h // ACTION_REPEAT) for h in PAPER_TASKS.values())  # policy steps, one episode a task
    envs_per_worker = -(-episodes // cores)
    lockstep_steps = seeds * evaluations * horizon_sum  # rollout steps, all episodes of an evaluation in parallel
    rollout_frames = seeds * evaluations * episodes * horizon_sum
    workers_s = lockstep_steps * envs_per_worker * env_step_ms / 1000  # the busiest worker, every step
    encoder_s = rollout_frames / gpu_img_per_s  # main process, between steps (lockstep: not overlapped)
    demo_frames = demos * horizon_sum
    return {
        "demo_build_s": demo_frames * env_step_ms / 1000 / cores + demos * 2 * horizon_sum * 0.003,  # + planning
        "demo_tokens_s": demo_frames / gpu_img_per_s,
        "bc_train_s": seeds * len(PAPER_TASKS) * 20_000 * bc_step_ms / 1000,
        "rollouts_s": workers_s + encoder_s,
        "rollout_frames": rollout_frames, "envs_per_worker": envs_per_worker,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="hammer-v3")
    parser.add_argument("--camera", default="corner3")
    parser.add_argument("--frames", type=int, default=60, help="frames per setting")
    parser.add_argument("--skip-smoke", action="store_true")
    parser.add_argument("--smoke-threads", type=int, default=None, help="--threads of the cpu-smoke run")
    parser.add_argument("--cores", type=int, default=16, help="CPU cores of the GPU machine (estimate)")
    parser.add_argument("--gpu-img-per-s", type=float, default=3000.0,
                        help="ViT-B/16 224 px bf16 inference on the GPU at batch ~50 (estimate)")
    parser.add_argument("--gpu-bc-step-ms", type=float, default=2.0,
                        help="one BC step (batch 128 x 197 x 768 tokens) on the GPU (estimate)")
    args = parser.parse_args()

    print(f"cores here: {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}, LP_NUM_THREADS="
          f"{os.environ['LP_NUM_THREADS']}, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    r = render_figures(args.task, args.camera, args.frames)
    print(f"\n1. rendering {args.task}/{args.camera}, {args.frames} frames per setting")
    for name in SETTINGS:
        f = r[name]
        print(f"   {name:16s} {f['frames_per_s_per_core']:6.1f} frames/s/core  ({f['cpu_ms']:6.1f} ms CPU, "
              f"{f['wall_ms']:6.1f} ms wall per frame)  {r['ratios'][name]:.2f}x the native-224 baseline")
    print(f"   rollout policy step: {ACTION_REPEAT} x physics {r['physics_ms']:.1f} + render "
          f"{r['hu-640x480-224']['cpu_ms']:.1f} + codec {r['codec_ms']:.1f} = {r['env_step_ms']:.1f} ms CPU")

    if not args.skip_smoke:
        s = run_smoke(args.smoke_threads)
        print("\n2. cpu-smoke (slotmim-eval manipulation --preset cpu-smoke, fresh folders)")
        print(f"   wall {s['wall_s']:.0f} s: demo catalog build {s['build_s']:.0f} s ({s['frames']} frames), "
              f"evaluation {s['eval_total_s']:.0f} s (train {s['run_seconds']['train_s']:.0f} s, rollouts "
              f"{s['run_seconds']['eval_s']:.0f} s), rest = start-up and encoder load")
        print(f"   {s['tail']}")

    e = paper_estimate(r["env_step_ms"], args.cores, args.gpu_img_per_s, args.gpu_bc_step_ms)
    total = e["demo_build_s"] + e["demo_tokens_s"] + e["bc_train_s"] + e["rollouts_s"]
    print(f"\n3. paper preset on 1 GPU + {args.cores} cores (estimate; env step {r['env_step_ms']:.1f} ms measured "
          f"here, GPU {args.gpu_img_per_s:.0f} img/s and {args.gpu_bc_step_ms} ms/BC step assumed)")
    print(f"   demo build {e['demo_build_s'] / 60:.1f} min, demo tokens {e['demo_tokens_s'] / 60:.1f} min, "
          f"BC training {e['bc_train_s'] / 60:.0f} min, rollouts {e['rollouts_s'] / 3600:.1f} h "
          f"({e['rollout_frames'] / 1e6:.1f}M frames, {e['envs_per_worker']} envs per worker)")
    print(f"   total about {total / 3600:.1f} h per encoder (8 tasks x 3 seeds)")


if __name__ == "__main__":
    main()
