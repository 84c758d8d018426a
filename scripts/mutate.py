#!/usr/bin/env python3
"""A small mutation check: does the test suite notice one-line bugs in the modules that carry the contracts?

Each mutant replaces one line of a module (found by its exact text, which must occur exactly once) in a
temporary copy of the tree, never in the working tree; then the test files mapped to that mutant run in
the copy (``pytest -x -q``, a per-mutant timeout). A mutant whose tests fail (or time out) is *killed*;
one whose tests pass *survived*: a bug the suite cannot see. Two sets: ``curated`` (the mutants the
tests were written against) and ``independent`` (a second set of the same kinds, written separately, to
tell whether the tests catch bugs in general or only the listed ones).

    python scripts/mutate.py                       # the curated set
    python scripts/mutate.py --set independent     # the second set
    python scripts/mutate.py --set all --only shards,knn --timeout 300
    python scripts/mutate.py --list                # check every mutant applies; run nothing

Not part of `.ci/run` (minutes per set). Exit status: 0 when every mutant was killed, 1 otherwise, 2 for
bad arguments or a mutant whose line is not found (the code moved: update the mutant).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutant:
    name: str  # area/what: "shards/offset"
    file: str  # relative to the repository root
    line: str  # the original line's text, stripped; must occur exactly once in the file
    new: str  # the replacement (indentation of the original is kept)
    tests: tuple[str, ...]  # the test files (or node ids) that must kill it


def M(name, file, line, new, *tests):
    # the fast in-process contract tests first: with -x a killed mutant stops there
    flat = [t for group in tests for t in ((group,) if isinstance(group, str) else group)]
    return Mutant(name, file, line, new, tuple(dict.fromkeys(sorted(flat, key=lambda t: t not in FAST))))


B = "builders/"
T = "tests/"
RESUME = T + "builders/test_runner_resume.py"
DEMO = T + "test_demo.py"
# the files the cases of the old tests/test_core.py went to
CORE = tuple(T + f for f in ("core/test_catalogs.py", "core/test_atomic.py", "core/test_tomlcfg.py",
                             "core/test_extras.py", "builders/test_recipes.py"))
IMAGES = T + "builders/test_images.py"
FUZZ = T + "builders/test_images_fuzz.py"
VERIFY = T + "builders/test_verify.py"
EGO = T + "builders/sources/ego4d/test_ego4d.py"
LOSSES = T + "slotmim/test_losses.py"
STEP = T + "slotmim/test_train_step.py"
DATA = T + "slotmim/test_loader.py"
TRAIN = T + "test_train_e2e.py"
REF = T + "slotmim/test_reference.py"
KNN = T + "evals/test_knn.py"
OBJ = T + "evals/test_objectness.py"
MANIP = (T + "evals/manipulation/test_manipulation.py::test_success_rules",  # node ids: its MuJoCo tests take minutes
         T + "evals/manipulation/test_manipulation.py::test_run_task_scores_a_policy_that_succeeds")
SCHED = T + "slotmim/test_schedules.py"
SLOT_LOSS = "slotmim/methods/loss_slotmim.py"
# the contract cases (once tests/test_contracts.py), now in the files of the modules they test: fast, in-process
SAMPLING = T + "builders/test_sampling.py"
SHARDS = T + "builders/test_shards.py"
SCHEMAS = T + "builders/test_schemas.py"
RUNNER = T + "builders/test_runner.py"
MP4 = T + "builders/sources/ego4d/test_mp4.py"
DIST = T + "slotmim/test_distributed.py"
FAST = {SAMPLING, SHARDS, SCHEMAS, RUNNER, MP4, DIST, IMAGES, DATA}

CURATED = [
    # sampling: rank = BLAKE2b(seed, id), the N lowest
    M("sampling/seed-ignored", B + "sampling.py", 'key = str(seed).encode()\n    blake2b = hashlib.blake2b',
      'key = b"0"\n    blake2b = hashlib.blake2b', CORE, SAMPLING),
    M("sampling/highest", B + "sampling.py", "best = heapq.nsmallest(count, stream, key=itemgetter(0))",
      "best = heapq.nlargest(count, stream, key=itemgetter(0))", CORE, SAMPLING),
    M("sampling/tie-break", B + "sampling.py",
      "pairs = sorted(zip(ranks.tolist(), records), key=lambda t: (t[0], t[1].id))",
      "pairs = list(zip(ranks.tolist(), records))", CORE, SAMPLING),
    # shards: member offsets
    M("shards/offset", B + "shards.py", "return header_at + tarfile.BLOCKSIZE  # ustar: one header block per member",
      "return header_at", CORE, SHARDS),
    M("shards/abort-keeps-temp", B + "shards.py", "self.tmp.unlink(missing_ok=True)", "pass", RESUME, SHARDS),
    # catalog merge: the flush every 131,072 rows
    M("merge/flush-drops-count", B + "schemas.py",
      "rows += pending_rows\n                    pending, pending_rows = [], 0",
      "pending, pending_rows = [], 0", SCHEMAS),
    M("merge/flush-keeps-pending", B + "schemas.py", "pending, pending_rows = [], 0\n            if pending:",
      "pending_rows = 0\n            if pending:", SCHEMAS),
    # build resume
    M("resume/size-unchecked", B + "shard_task.py", "if not tar.exists() or tar.stat().st_size != result.bytes:",
      "if not tar.exists():", RESUME, RESUME),
    M("resume/inputs-unchecked", B + "shard_task.py", "if inputs is not None and result.inputs != inputs:",
      "if False:", RESUME, RESUME),
    M("resume/missing-tar", B + "shard_task.py", "if not tar.exists() or tar.stat().st_size != result.bytes:",
      "if tar.exists() and tar.stat().st_size != result.bytes:", RESUME, RESUME),
    # video: the ctts box reader
    M("video/largesize", B + "sources/ego4d/mp4.py", "header = 16", "header = 8", MP4, EGO),
    M("video/size0", B + "sources/ego4d/mp4.py", "size = file_size - pos", "break", MP4, EGO),
    M("video/ctts-signed", B + "sources/ego4d/mp4.py",
      "return np.repeat(runs[:, 1], runs[:, 0].astype(np.uint32).astype(np.int64))",
      "return np.repeat(np.abs(runs[:, 1]), runs[:, 0].astype(np.uint32).astype(np.int64))", MP4, EGO),
    # losses
    M("losses/sk-no-column-norm", SLOT_LOSS,
      "q /= q.sum(dim=0, keepdim=True).clamp(min=torch.finfo(torch.float32).tiny)",
      "pass", LOSSES),
    M("losses/within-view-unmasked", SLOT_LOSS, "return (ce * mask).sum() / mask.sum().clamp(min=1.0)",
      "return ce.mean()", LOSSES),
    M("losses/contrastive-2tau", SLOT_LOSS, "return loss * (2 * temp) if scale_2tau else loss",
      "return loss", LOSSES),
    M("losses/ema-momentum", "slotmim/layers.py", "torch._foreach_add_(t_params, s_params, alpha=1.0 - momentum)",
      "torch._foreach_add_(t_params, s_params, alpha=1.0 - momentum + 1e-3)", SCHED, LOSSES),
    # alignment
    M("alignment/no-flip-back", "slotmim/methods/alignment.py",
      "return torch.where(flipped.view(-1, 1, 1, 1), aligned.flip(-1), aligned)",
      "return aligned", LOSSES, REF),
    M("alignment/intersection", "slotmim/methods/alignment.py", "x0 = torch.maximum(box_a[:, 0], box_b[:, 0])",
      "x0 = torch.minimum(box_a[:, 0], box_b[:, 0])", LOSSES, REF),
    # data loader: the (rank, role) deal
    M("data/same-shards-every-rank", "slotmim/loader.py", "own = order[self.rank * num_workers + role:: streams]",
      "own = order[role:: streams]", DATA, DATA),
    M("data/epoch-not-reshuffled", "slotmim/loader.py",
      'random.Random(_seed(self.seed, "shards", epoch)).shuffle(order)',
      'random.Random(_seed(self.seed, "shards", 0)).shuffle(order)', DATA, DATA),
    # distributed
    M("distributed/gather-own-only", "slotmim/distributed.py", "dist.all_gather(gathered, send)",
      "gathered = [send] * world_size()", TRAIN, DIST),
    M("distributed/mean-no-divide", "slotmim/distributed.py", "tensor /= world_size()", "pass", TRAIN, DIST),
    # evals: objectness, k-NN, manipulation scoring
    M("objectness/void-in-union", "evals/objectness.py", "union = union_bug - predicted_void[None, :]",
      "union = union_bug", OBJ),
    M("objectness/min-not-max", "evals/objectness.py",
      "return ObjectIoU(objects, iou.max(axis=1), iou_bug.max(axis=1))",
      "return ObjectIoU(objects, iou.mean(axis=1), iou_bug.max(axis=1))", OBJ),
    M("knn/unweighted", "evals/knn.py", "weights = (distances / temperature).exp()",
      "weights = torch.ones_like(distances)", KNN),
    M("knn/top5-is-top1", "evals/knn.py", "correct5 += int(hits.any(dim=1).sum())",
      "correct5 += int(hits[:, 0].sum())", KNN),
    M("manipulation/more-than-is-at-least", "evals/manipulation/rollout.py",
      "return int(success.sum()) > self.min_steps",
      "return int(success.sum()) >= self.min_steps", MANIP),
    M("manipulation/all-fail", "evals/manipulation/rollout.py",
      'out[rule.name] = 100.0 * float(np.mean([rule(row) for row in flags])) if len(flags) else float("nan")',
      'out[rule.name] = 0.0', MANIP),
    # image stage
    M("images/la-on-black", "slotmim_core/images.py", "background = Image.new(\"RGB\", rgba.size, (255, 255, 255))",
      "background = Image.new(\"RGB\", rgba.size, (0, 0, 0))", IMAGES, IMAGES, FUZZ),
    M("images/16bit-scale", "slotmim_core/images.py", "arr = arr / 257.0", "arr = arr / 256.0", IMAGES, IMAGES, FUZZ),
    M("images/target-rounding", "slotmim_core/images.py", "return max(1, round(width * scale)), max_side",
      "return max(1, int(width * scale)), max_side", IMAGES, IMAGES, CORE),
    M("images/no-end-marker-check", "slotmim_core/images.py",
      'return Reject("truncated image", "JPEG has no end-of-image marker")',
      "pass", IMAGES, FUZZ),
]

INDEPENDENT = [
    M("sampling/rank-little-endian", B + "sampling.py", 'return int.from_bytes(digest, "big")',
      'return int.from_bytes(digest, "little")', CORE, SAMPLING),
    M("sampling/offered-count", B + "sampling.py", "offered += 1", "offered += 2", CORE, SAMPLING),
    M("shards/mtime", B + "shards.py", "info.mtime = MTIME", "info.mtime = MTIME + 1",
      RESUME, CORE, SHARDS),
    M("shards/count", B + "shards.py", "self.count += 1", "pass", CORE, SHARDS),
    M("merge/order", B + "schemas.py", "pending.append(tbl)", "pending.insert(0, tbl)", SCHEMAS),
    M("resume/rejects-part-ignored", B + "shard_task.py",
      'if not part.exists() or not part_path(parts_dir, index, "rejects").exists():', "if not part.exists():",
      RESUME, RESUME),
    M("resume/worker-no-abort", B + "shard_task.py", "writer.abort()", "pass", RESUME, RUNNER, RESUME),
    M("video/moov-largesize", B + "sources/ego4d/mp4.py", "size, header = struct.unpack_from(\">Q\", head, 8)[0], 16",
      "size, header = struct.unpack_from(\">Q\", head, 8)[0], 8", MP4, EGO),
    M("video/inner-size0", B + "sources/ego4d/mp4.py", "size = end - pos", "return", MP4, EGO),
    M("video/moof", B + "sources/ego4d/mp4.py",
      "break  # fragmented: FFmpeg's index is built lazily", "pass", MP4, EGO),
    M("losses/sk-iterations", SLOT_LOSS, "for _ in range(n_iters):", "for _ in range(max(1, n_iters - 2)):",
      LOSSES),
    M("losses/attentive-pool-norm", SLOT_LOSS, "attn = attn / attn.sum(dim=1, keepdim=True)",
      "attn = attn / attn.sum(dim=2, keepdim=True)", LOSSES),
    M("losses/invalid-keys", SLOT_LOSS,
      "logits = logits.masked_fill(~key_valid.unsqueeze(0), torch.finfo(logits.dtype).min)",
      "logits = logits", LOSSES),
    M("losses/ema-skip", "slotmim/layers.py", "m = torch.where(skip > 0, 1.0, momentum).to(t_params[0].dtype)",
      "m = torch.tensor(momentum).to(t_params[0].dtype)", SCHED, STEP),
    M("alignment/box-y", "slotmim/methods/alignment.py", "y1 = (region[:, 3] - crop[:, 1]) / ch * grid_h",
      "y1 = (region[:, 3] - crop[:, 1]) / cw * grid_h", LOSSES, REF),
    M("data/role-offset", "slotmim/loader.py", "return (worker + self.plan.start_step) % num_workers, num_workers",
      "return worker % num_workers, num_workers", DATA, TRAIN),
    M("distributed/max-is-sum", "slotmim/distributed.py", "dist.all_reduce(tensor, op=dist.ReduceOp.MAX)",
      "dist.all_reduce(tensor)", TRAIN, DIST),
    M("objectness/object-totals", "evals/objectness.py",
      "predicted = keep_f.sum(axis=1) * float(patch_size * patch_size)  # M",
      "predicted = keep_f.sum(axis=1) * float(patch_size)  # M", OBJ),
    M("knn/k-off-by-one", "evals/knn.py", "k_eff = min(int(k), len(train_features))",
      "k_eff = min(int(k), len(train_features)) - (1 if k > 1 else 0)", KNN),
    M("knn/chunk-labels", "evals/knn.py", "targets = test_labels[start : start + chunk_size]",
      "targets = test_labels[:len(feats)]", KNN),
    M("manipulation/final-is-first", "evals/manipulation/rollout.py", "return bool(success[-1])",
      "return bool(success[0])", MANIP),
    M("images/p-transparency", "slotmim_core/images.py",
      'img = img.convert("RGBA" if "transparency" in img.info else "RGB")', 'img = img.convert("RGB")',
      IMAGES, IMAGES, FUZZ),
    M("images/upscale", "slotmim_core/images.py", "if max_side <= 0 or short <= max_side:", "if max_side <= 0:",
      IMAGES, CORE),
]

SETS = {"curated": CURATED, "independent": INDEPENDENT, "all": CURATED + INDEPENDENT}


def apply(text: str, mutant: Mutant) -> str:
    """The file text with the mutant's line(s) replaced; ValueError when the line is not there exactly once."""
    old_lines = mutant.line.split("\n")
    lines = text.split("\n")
    hits = [i for i in range(len(lines) - len(old_lines) + 1)
            if all(lines[i + j].strip() == old_lines[j].strip() for j in range(len(old_lines)))]
    if len(hits) != 1:
        raise ValueError(f"{mutant.name}: the line {old_lines[0]!r} occurs {len(hits)} times in {mutant.file}")
    i = hits[0]
    indent = lines[i][: len(lines[i]) - len(lines[i].lstrip())]
    new = [indent + part.strip() if k == 0 else part for k, part in enumerate(mutant.new.split("\n"))]
    # later lines of a multi-line replacement carry their own indentation
    return "\n".join(lines[:i] + new + lines[i + len(old_lines):])


def copy_tree(dest: Path) -> None:
    """The tracked and untracked-but-not-ignored files of the working tree (no caches, no .venv)."""
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                           check=True, capture_output=True).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = REPO / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def run_tests(tree: Path, tests: tuple[str, ...], timeout: float) -> tuple[str, float, str]:
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1", "MUJOCO_GL":
           os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-m", "not slow", *tests]
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", time.perf_counter() - start, ""
    tail = (proc.stdout + proc.stderr).strip().splitlines()
    return ("passed" if proc.returncode == 0 else f"rc={proc.returncode}"), time.perf_counter() - start, \
        (tail[-1] if tail else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--set", choices=sorted(SETS), default="curated")
    parser.add_argument("--only", default="", help="comma-separated substrings of mutant names")
    parser.add_argument("--timeout", type=float, default=420.0, help="seconds per mutant (a timeout is a kill)")
    parser.add_argument("--list", action="store_true", help="check that every mutant applies, run nothing")
    parser.add_argument("--baseline", action="store_true", help="first run every mapped test set unmutated")
    args = parser.parse_args(argv)
    mutants = SETS[args.set]
    if args.only:
        wanted = [w for w in args.only.split(",") if w]
        mutants = [m for m in mutants if any(w in m.name for w in wanted)]
        if not mutants:
            print(f"mutate: no mutant matches --only {args.only!r}", file=sys.stderr)
            return 2
    if args.timeout <= 0:
        print("mutate: --timeout must be > 0", file=sys.stderr)
        return 2
    for m in mutants:  # every mutant must apply before anything runs
        try:
            apply((REPO / m.file).read_text(), m)
        except (OSError, ValueError) as exc:
            print(f"mutate: {exc}", file=sys.stderr)
            return 2
        for t in m.tests:
            if not (REPO / t.split("::")[0]).is_file():
                print(f"mutate: {m.name}: no test file {t}", file=sys.stderr)
                return 2
    if args.list:
        for m in mutants:
            print(f"{m.name:40s} {m.file}  ->  {' '.join(m.tests)}")
        print(f"{len(mutants)} mutants apply")
        return 0
    # SIGTERM unwinds like Ctrl-C: the running pytest is killed and the temporary tree removed
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    with tempfile.TemporaryDirectory(prefix="mutate-") as tmp:
        tree = Path(tmp) / "tree"
        copy_tree(tree)
        if args.baseline:
            for tests in sorted({m.tests for m in mutants}):
                status, seconds, tail = run_tests(tree, tests, args.timeout)
                print(f"baseline {' '.join(tests)}: {status} in {seconds:.0f} s  {tail}", flush=True)
                if status != "passed":
                    print("mutate: the unmutated tests do not pass; fix that first", file=sys.stderr)
                    return 2
        survived = []
        for n, m in enumerate(mutants, 1):
            target = tree / m.file
            original = target.read_text()
            target.write_text(apply(original, m))
            try:
                status, seconds, tail = run_tests(tree, m.tests, args.timeout)
            finally:
                target.write_text(original)
            verdict = "survived" if status == "passed" else "killed"
            if verdict == "survived":
                survived.append(m)
            print(f"[{n}/{len(mutants)}] {verdict:8s} {m.name:40s} {seconds:5.0f} s  {status}  {tail[:90]}", flush=True)
    killed = len(mutants) - len(survived)
    print(f"{args.set}: {killed}/{len(mutants)} killed ({100.0 * killed / len(mutants):.0f}%)"
          + (f"; survived: {', '.join(m.name for m in survived)}" if survived else ""))
    return 0 if not survived else 1


if __name__ == "__main__":
    sys.exit(main())
