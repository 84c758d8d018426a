"""Issue 15, trainer and evaluation side, through the real CLIs on real files:

- checkpoints are data: a crafted pickle whose payload would create a marker file is refused (one line,
  exit 2) by `--resume`, `slotmim-train export`, `slotmim-eval -e slotmim:FILE` and `-e timm:ARCH@FILE`;
  our own checkpoints load with `torch.load(weights_only=True)` and resume exactly (test_slotmim_train);
- a catalog's `shard` paths stay inside its own shards/ folder;
- damaged checkpoints/exports are one line, exit 2; stale checkpoint temp files of dead processes go away.
"""

from __future__ import annotations

import os
import pickle
import shutil
import subprocess

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from slotmim.checkpoint import CHECKPOINT_FORMAT
from tests.helpers import without_coverage
from tests.helpers.slotmim_catalogs import BIN, SUBPROCESS_ENV, TINY

ARCH = "vit_tiny_patch16_224"


def _cli(tool, *args, cwd=None):
    env = {**SUBPROCESS_ENV, "COLUMNS": "200"}
    return subprocess.run([str(BIN / tool), *map(str, args)], capture_output=True, text=True, env=env, timeout=180,
                          cwd=cwd)


def _one_line_exit_2(proc, *fragments):
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr[-3000:])
    assert len(lines) == 1, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def tiny_run(tiny_catalog, tmp_path_factory):
    """2 steps of the tiny model, run in this process (slotmim-train's entry point; the tests below use real
    processes where the process matters)."""
    from slotmim.cli import main

    out = tmp_path_factory.mktemp("sec") / "run"
    args = ["--catalog", str(tiny_catalog), *TINY, "--batch-size", "8", "--max-steps", "2", "--out", str(out)]
    assert main(args) == 0
    return out


class _Payload:
    """Unpickling this runs `touch MARKER` (what a hostile last.pt would do with worse commands)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _crafted(path, marker, zip_format=True):
    payload = {"format": CHECKPOINT_FORMAT, "config": {}, "step": 1, "model": {"x": torch.zeros(1)},
               "extra": _Payload(marker)}
    if zip_format:
        torch.save(payload, path)
    else:  # a bare pickle stream, as older tools write
        path.write_bytes(pickle.dumps(payload, protocol=2))
    return path


@pytest.mark.parametrize("zip_format", [True, False], ids=["torch-save", "bare-pickle"])
def test_crafted_pickle_is_refused_everywhere_and_never_runs(tiny_catalog, tiny_run, tmp_path, zip_format):
    marker = tmp_path / "MARKER"
    evil = _crafted(tmp_path / "evil.pt", marker, zip_format)
    # the payload is real: full unpickling runs it (a bare pickle runs it before torch sees no magic number)
    try:
        torch.load(evil, weights_only=False)
    except RuntimeError:
        assert not zip_format
    assert marker.exists()
    marker.unlink()

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    shutil.copy(evil, run / "checkpoints" / "last.pt")
    attempts = {
        "resume": ("slotmim-train", "--catalog", tiny_catalog, *TINY, "--batch-size", "8", "--max-steps", "4",
                   "--out", run, "--resume"),
        "export": ("slotmim-train", "export", evil, tmp_path / "out.safetensors"),
        "eval-slotmim": ("slotmim-eval", "kbar", "-e", f"slotmim:{evil}", "--catalog", tiny_catalog,
                         "--out", tmp_path / "k1.json"),
        "eval-timm": ("slotmim-eval", "kbar", "-e", f"timm:{ARCH}@{evil}", "--catalog", tiny_catalog,
                      "--out", tmp_path / "k2.json"),
    }
    if not zip_format:  # the same refusal; two entry points are enough for the second format
        attempts = {k: attempts[k] for k in ("export", "eval-timm")}
    for name, (tool, *args) in attempts.items():
        line = _one_line_exit_2(_cli(tool, *args), "refused", "arbitrary code")
        assert "system" in line, (name, line)  # names what it asked for
        assert not marker.exists(), name
    assert not (tmp_path / "out.safetensors").exists()
    assert not list(tmp_path.glob("k*.json"))


def test_our_checkpoints_are_weights_only_data(tiny_run):
    ckpt = torch.load(tiny_run / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["format"] == CHECKPOINT_FORMAT and ckpt["version"] == 2 and isinstance(ckpt["config"], dict)
    rng = ckpt["ranks"][0]["rng"]
    assert isinstance(rng["python"]["state"], torch.Tensor) and isinstance(rng["numpy"]["keys"], torch.Tensor)
    assert isinstance(rng["torch"], torch.Tensor)


def test_incomplete_and_damaged_files_are_one_line(tiny_catalog, tiny_run, tmp_path):
    no_config = tmp_path / "noconfig.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "step": 3, "model": {}}, no_config)
    _one_line_exit_2(_cli("slotmim-train", "export", no_config, tmp_path / "o.safetensors"),
                     "'config' entry is missing")
    _one_line_exit_2(_cli("slotmim-eval", "kbar", "-e", f"slotmim:{no_config}", "--catalog", tiny_catalog,
                          "--out", tmp_path / "k.json"), "'config' entry is missing")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((tiny_run / "checkpoints" / "last.pt").read_bytes()[:5000])
    _one_line_exit_2(_cli("slotmim-train", "export", truncated, tmp_path / "o.safetensors"), "could not be read")

    export = tmp_path / "teacher.safetensors"
    assert _cli("slotmim-train", "export", tiny_run / "checkpoints" / "last.pt", export).returncode == 0
    heads = tmp_path / "teacher.heads.safetensors"
    data = export.read_bytes()
    garbage, half = tmp_path / "garbage.safetensors", tmp_path / "half.safetensors"
    garbage.write_bytes(b"garbage" * 10)
    half.write_bytes(data[: len(data) // 2])
    shutil.copy(heads, tmp_path / "half.heads.safetensors")  # with heads: the SlotMIM teacher path
    for spec, bad, fragment in [(f"slotmim:{half}", half, "not a readable safetensors"),  # teacher + heads
                                (f"slotmim:{garbage}", garbage, "not a readable safetensors"),  # backbone only
                                (f"timm:{ARCH}@{garbage}", garbage, "not a readable safetensors")]:
        line = _one_line_exit_2(_cli("slotmim-eval", "kbar", "-e", spec, "--catalog", tiny_catalog,
                                     "--out", tmp_path / "k.json"), str(bad))
        assert fragment in line, line
    assert not (tmp_path / "k.json").exists()


def test_stale_checkpoint_temps_of_dead_processes_are_swept(tiny_catalog, tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = run / "checkpoints" / f".last.pt.tmp-{dead.pid}"
    stale.write_bytes(b"half a checkpoint")
    live = run / "checkpoints" / f".last.pt.tmp-{os.getpid()}"  # a writer that is still running
    live.write_bytes(b"in progress")
    proc = _cli("slotmim-train", "--catalog", tiny_catalog, *TINY, "--batch-size", "8", "--max-steps", "3",
                "--out", run, "--resume")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not stale.exists() and live.exists()


def _relocated_catalog(tiny_catalog, tmp_path, shard_value):
    """A copy of the tiny catalog whose first shard's rows point at `shard_value` (a real tar outside)."""
    folder = tmp_path / "cat"
    shutil.copytree(tiny_catalog.parent, folder)
    table = pq.read_table(folder / "catalog.parquet")
    first = sorted(set(table.column("shard").to_pylist()))[0]
    outside = tmp_path / "outside.tar"
    shutil.copy(folder / "shards" / first, outside)  # readable, so only the check stops it
    (tmp_path / "cat" / "shards" / first).unlink()
    value = shard_value(outside)
    shards = [value if s == first else s for s in table.column("shard").to_pylist()]
    table = table.set_column(table.schema.get_field_index("shard"), "shard", pa.array(shards))
    pq.write_table(table, folder / "catalog.parquet")
    return folder, value


@pytest.mark.parametrize("kind", ["absolute", "dotdot", "symlink"])
def test_shard_paths_stay_inside_the_catalog(tiny_catalog, tiny_run, tmp_path, kind):
    if kind == "symlink":  # issue 26 item 13: a plain name whose file is a link out of the build
        def shard_value(p):
            (tmp_path / "cat" / "shards" / "linked.tar").symlink_to(p)
            return "linked.tar"
    else:
        shard_value = (lambda p: str(p)) if kind == "absolute" else (lambda p: f"../../{p.name}")
    folder, value = _relocated_catalog(tiny_catalog, tmp_path, shard_value)
    assert (folder / "shards" / value).is_file()  # the path does reach a real tar
    out = tmp_path / "run"
    proc = _cli("slotmim-train", "--catalog", folder, *TINY, "--batch-size", "8", "--max-steps", "2", "--out", out)
    _one_line_exit_2(proc, "leaves the catalog's shards/ folder", value)
    assert not out.exists()
    proc = _cli("slotmim-eval", "kbar", "-e", f"slotmim:{tiny_run}", "--catalog", folder, "--img-size", "64",
                "--out", tmp_path / "k.json")
    _one_line_exit_2(proc, "leaves the catalog's shards/ folder", value)
    assert not (tmp_path / "k.json").exists()


@pytest.mark.parametrize("args, message", [
    (["--max-steps", "0"], "train.max_steps must be a finite number at least 1, got 0"),
    (["--max-steps", "-1"], "train.max_steps must be a finite number at least 1, got -1"),
    (["--epochs", "0"], "train.epochs must be a finite number above 0, got 0.0"),
    (["--epochs", "-1"], "train.epochs must be a finite number above 0, got -1.0"),
    (["--epochs", "nan"], "train.epochs must be a finite number above 0, got nan"),
    (["--batch-size", "0"], "train.batch_size must be positive"),
    (["--stop-at", "0"], "--stop-at must be a step of 1 or more"),
    (["--set", "model.img_size=0"], "model.img_size must be a finite number in [1, 4096], got 0"),
    (["--set", "model.img_size=60"], "model.img_size 60 is not a multiple of the patch size 8"),
    (["--set", "model.arch=nosuch"], "model.arch 'nosuch' is not a timm architecture"),
    (["--set", "model.arch=resnet18"], "model.arch 'resnet18' does not build"),
    (["--set", "train.num_workers=-1"], "train.num_workers must be a finite number in [0, 256], got -1"),
    (["--set", "loss.slot_temp=nan"], "slotmim.slot_temp must be a finite number above 0"),  # old key, new name
    (["--set", "views.crop_scale=[0.9, 0.2]"], "views.crop_scale is a (min, max) pair"),
])
def test_bad_lengths_and_values_are_one_line_and_write_nothing(tiny_catalog, tmp_path, capsys, args, message):
    from slotmim.cli import main

    out = tmp_path / "run"
    assert main(["--catalog", str(tiny_catalog), *TINY, "--batch-size", "8", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert message in _one_line_exit_2(subprocess.CompletedProcess([], 2, "", err))
    assert not out.exists()


def test_resume_on_another_catalog_is_refused_unless_allowed(tiny_catalog, tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    other = tmp_path / "other"
    shutil.copytree(tiny_catalog.parent, other)
    before = (run / "checkpoints" / "last.pt").read_bytes()
    common = ["--catalog", other, *TINY, "--batch-size", "8", "--max-steps", "3", "--out", run, "--resume"]
    _one_line_exit_2(_cli("slotmim-train", *common), "trained on", "--allow-other-catalog")
    assert (run / "checkpoints" / "last.pt").read_bytes() == before
    proc = _cli("slotmim-train", *common, "--allow-other-catalog")
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["step"] == 3 and ckpt["pretrain_dataset"] == "tiny+other"


def test_a_rebuilt_or_moved_catalog_is_the_same_catalog(tiny_catalog, tmp_path):
    from slotmim.errors import SlotMIMError
    from slotmim.loader import open_catalog
    from slotmim.train import resumed_pretrain_dataset

    moved = tmp_path / "moved"
    shutil.copytree(tiny_catalog.parent, moved)
    (moved / "build.json").write_text('{"recipe": "tiny", "plan_digest": "d1"}')
    catalog = open_catalog(moved)
    ckpt = {"catalog": str(tiny_catalog), "catalog_digest": "d1", "pretrain_dataset": "tiny"}
    assert resumed_pretrain_dataset(ckpt, catalog, tmp_path, allow_other=False) == "tiny"
    with pytest.raises(SlotMIMError, match="--allow-other-catalog"):
        resumed_pretrain_dataset({**ckpt, "catalog_digest": "d0"}, catalog, tmp_path, allow_other=False)
    same_path = {"catalog": str(moved / "catalog.parquet"), "pretrain_dataset": "tiny"}
    assert resumed_pretrain_dataset(same_path, catalog, tmp_path, allow_other=False) == "tiny"


# ------------------------------------------------------------------ issue 26 item 10: model sizes are capped

AS_LIMIT = 10 * 2**30  # every model-size case runs under `ulimit -v`: a missed refusal fails to allocate,
                       # it never takes the machine's memory


def _limited_cli(tool, *args):
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT, AS_LIMIT))

    env = {**SUBPROCESS_ENV, "COLUMNS": "200"}
    return subprocess.run([str(BIN / tool), *map(str, args)], capture_output=True, text=True, env=env, timeout=180,
                          preexec_fn=limit)


SIZE_CASES = [
    ("model.depth=100000", "model.depth must be a finite number in [1, 64], got 100000"),
    ("model.num_prototypes=1000000000", "model.num_prototypes must be a finite number in [1, 262144]"),
    ("train.num_workers=100000", "train.num_workers must be a finite number in [0, 256], got 100000"),
    ("model.projector_hidden_dim=100000000", "model.projector_hidden_dim must be a finite number in [1, 262144]"),
    ("head.out_dim=100000000", "head.out_dim must be a finite number in [1, 262144]"),
    # inside every range, but 1.3B parameters x (student + teacher) x 2.5 for training: far past 10 GiB
    ("model.arch=vit_huge_patch14_224", "needs about"),
]

# One real process under the address-space limit runs every model-size case through slotmim-train's entry point
# (`slotmim.cli.main`, what the console script calls), each with its own stderr (file descriptor 2, so whatever
# writes there is caught) and exit status: one interpreter start instead of one per case.
_SIZES_DRIVER = """
import json, os, sys, tempfile, traceback
from slotmim.cli import main
results = []
for args in json.loads(sys.argv[1]):
    with tempfile.TemporaryFile() as err:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(err.fileno(), 2)
        try:
            code = main(args)
        except SystemExit as exc:
            code = exc.code
        except BaseException:
            traceback.print_exc()
            code = "raised"
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        err.seek(0)
        results.append([code, err.read().decode(errors="replace")])
print(json.dumps(results))
"""


@pytest.fixture(scope="module")
def size_refusals(tiny_catalog, tmp_path_factory):
    """{setting: (completed process of that case, its --out folder)} for every SIZE_CASES setting."""
    import json
    import resource
    import sys

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT, AS_LIMIT))

    root = tmp_path_factory.mktemp("sizes")
    cases = []
    for n, (setting, _) in enumerate(SIZE_CASES):
        extra = ["--set", "model.depth=64", "--set", "model.patch_size=8"] if "vit_huge" in setting else []
        cases.append(["--catalog", str(tiny_catalog), *TINY, "--batch-size", "8", "--max-steps", "1",
                      "--set", setting, *extra, "--out", str(root / f"run{n}")])
    env = {**SUBPROCESS_ENV, "COLUMNS": "200"}
    proc = subprocess.run([sys.executable, "-c", _SIZES_DRIVER, json.dumps(cases)], capture_output=True, text=True,
                          env=env, timeout=600, preexec_fn=limit)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    return {setting: (subprocess.CompletedProcess(case, code, "", err), root / f"run{n}")
            for n, ((setting, _), case, (code, err)) in enumerate(zip(SIZE_CASES, cases, results))}


@pytest.mark.parametrize("setting, message", SIZE_CASES)
def test_model_sizes_are_refused_before_anything_is_allocated(size_refusals, setting, message):
    proc, out = size_refusals[setting]
    line = _one_line_exit_2(proc, message)
    if "needs about" in message:
        assert "address-space limit (ulimit -v)" in line and "GiB" in line, line
    assert not out.exists()


def test_sizes_in_checkpoint_and_heads_configs_are_checked(tiny_catalog, tiny_run, tmp_path):
    """The same bounds where a config comes from a file: a weights-only checkpoint's config and an export's
    heads config (they used to reach the allocator: tracebacks)."""
    import json

    from safetensors import safe_open
    from safetensors.torch import save_file

    ckpt = torch.load(tiny_run / "checkpoints" / "last.pt", weights_only=True)
    for name, edit, message in [("protos.pt", {"num_prototypes": 10**9}, "model.num_prototypes must be"),
                                ("wide.pt", {"projector_hidden_dim": 262144, "arch": "vit_huge_patch14_224",
                                             "depth": 64}, "needs about")]:
        bad = {**ckpt, "config": {**ckpt["config"], "model": {**ckpt["config"]["model"], **edit}}}
        torch.save(bad, tmp_path / name)
        _one_line_exit_2(_limited_cli("slotmim-train", "export", tmp_path / name, tmp_path / "o.safetensors"),
                         str(tmp_path / name), message)
        assert not (tmp_path / "o.safetensors").exists()
    export = tmp_path / "teacher.safetensors"
    assert _cli("slotmim-train", "export", tiny_run / "checkpoints" / "last.pt", export).returncode == 0
    heads = tmp_path / "teacher.heads.safetensors"
    with safe_open(str(heads), framework="pt") as f:
        tensors, meta = {k: f.get_tensor(k) for k in f.keys()}, f.metadata()
    config = json.loads(meta["config"])
    config["model"]["num_prototypes"] = 10**9
    save_file(tensors, str(heads), metadata={**meta, "config": json.dumps(config)})
    proc = _limited_cli("slotmim-eval", "kbar", "-e", f"slotmim:{export}", "--catalog", tiny_catalog,
                        "--img-size", "64", "--out", tmp_path / "k.json")
    _one_line_exit_2(proc, str(heads), "model.num_prototypes must be")
    assert not (tmp_path / "k.json").exists()


def _damage(ckpt, kind):
    ckpt = dict(ckpt)
    if kind == "model-shape":
        key = next(iter(ckpt["model"]))
        ckpt["model"] = {**ckpt["model"], key: torch.zeros(3, 1)}
    elif kind == "ranks-empty":
        ckpt["ranks"] = []
    elif kind == "optimizer-groups":
        opt = dict(ckpt["optimizer"])
        opt["param_groups"] = opt["param_groups"][:1]
        ckpt["optimizer"] = opt
    elif kind == "optimizer-moment":
        opt = dict(ckpt["optimizer"])
        first = next(iter(opt["state"]))
        opt["state"] = {**opt["state"], first: {**opt["state"][first], "exp_avg": torch.zeros(7, 7)}}
        ckpt["optimizer"] = opt
    elif kind == "kbar-fields":
        ckpt["kbar"] = {"total": 1.0, "count": 2, "extra": 3}
    elif kind == "kbar-values":
        ckpt["kbar"] = {"total": "many", "count": 2}
    elif kind == "step-negative":
        ckpt["step"] = -5
    elif kind == "skipped-negative":
        ckpt["skipped_steps"] = -1
    return ckpt


@pytest.mark.parametrize("kind, message", [
    ("model-shape", "its 'model' entry does not fit this run"),
    ("ranks-empty", "it holds no rank state (ranks = [])"),
    ("optimizer-groups", "its 'optimizer' entry does not fit this run"),
    ("optimizer-moment", "its 'optimizer' entry does not fit this run"),
    ("kbar-fields", "its 'kbar' entry does not fit this run"),
    ("kbar-values", "its 'kbar' entry does not fit this run"),
    ("step-negative", "its step is -5, expected 0 or more"),
    ("skipped-negative", "its 'skipped_steps' is -1, expected a count of 0 or more"),
])
def test_resume_from_a_damaged_checkpoint_is_one_line(tiny_catalog, tiny_run, tmp_path, capsys, kind, message):
    """Issue 26 items 11 and 13: each damaged entry used to be a traceback at resume (or later, at the first step);
    step = -5 was accepted."""
    from slotmim.cli import main

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    last = run / "checkpoints" / "last.pt"
    torch.save(_damage(torch.load(last, weights_only=True), kind), last)
    before = last.read_bytes()
    code = main(["--catalog", str(tiny_catalog), *TINY, "--batch-size", "8", "--max-steps", "4", "--out", str(run),
                 "--resume"])
    err = capsys.readouterr().err
    assert code == 2, err
    line = _one_line_exit_2(subprocess.CompletedProcess([], 2, "", err), str(last))
    assert message in line, line
    assert last.read_bytes() == before  # nothing was written over it


def test_an_export_is_replaced_as_a_pair_and_its_heads_are_checked(tiny_catalog, tiny_run, tmp_path):
    """Issue 26 items 11 and 13: a heads file that is a folder, FIFO or /dev/zero link silently gave a
    backbone-only encoder; NaN or int8 prototypes were accepted; a backbone with another export's heads was
    loaded as one teacher; an export onto a full disk was a SafetensorError traceback."""
    import resource

    from safetensors import safe_open
    from safetensors.torch import save_file

    from evals.encoders import load_encoder
    from slotmim_core.errors import UserError

    def refused(*fragments):  # the real loader on the real files, in this process (one CLI run below)
        with pytest.raises(UserError) as info:
            load_encoder(f"slotmim:{first}", img_size=64)
        for fragment in fragments:
            assert fragment in str(info.value), str(info.value)

    first, second = tmp_path / "a" / "t.safetensors", tmp_path / "b" / "t.safetensors"
    for target in (first, second):
        assert _cli("slotmim-train", "export", tiny_run / "checkpoints" / "last.pt", target).returncode == 0
    heads = first.with_name("t.heads.safetensors")
    original = heads.read_bytes()
    # another export's heads beside this backbone: what a crash between the two renames (or a copy) leaves
    shutil.copy(second.with_name("t.heads.safetensors"), heads)
    refused("does not belong to t.safetensors", "different exports")
    heads.write_bytes(original)
    with safe_open(str(heads), framework="pt") as f:
        tensors, meta = {k: f.get_tensor(k) for k in f.keys()}, f.metadata()
    for name, bad in [("NaN", tensors["prototype_layer.weight"].clone().fill_(float("nan"))),
                      ("int8", tensors["prototype_layer.weight"].to(torch.int8))]:
        save_file({**tensors, "prototype_layer.weight": bad}, str(heads), metadata=meta)
        refused(str(heads), name)
    heads.unlink()
    heads.mkdir()
    refused(str(heads), "is a folder")
    heads.rmdir()
    os.mkfifo(heads)
    _one_line_exit_2(_cli("slotmim-eval", "kbar", "-e", f"slotmim:{first}", "--catalog", tiny_catalog,
                          "--img-size", "64", "--out", tmp_path / "k.json"), str(heads), "is a FIFO")
    heads.unlink()
    heads.symlink_to("/dev/zero")
    refused(str(heads), "/dev/zero, a character device")
    heads.unlink()
    heads.write_bytes(original)
    assert load_encoder(f"slotmim:{first}", img_size=64).num_prototypes > 0

    # onto a "full" disk (a 64 KB file-size limit): one line, and the previous pair is kept as it was
    before = (first.read_bytes(), heads.read_bytes())

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))

    proc = subprocess.run([str(BIN / "slotmim-train"), "export", str(tiny_run / "checkpoints" / "last.pt"),
                           str(first)], capture_output=True, text=True,
                          env=without_coverage({**SUBPROCESS_ENV, "COLUMNS": "200"}), timeout=180,
                          preexec_fn=small_files)
    _one_line_exit_2(proc, f"export to {first} failed", "previous export")
    assert (first.read_bytes(), heads.read_bytes()) == before
    assert sorted(p.name for p in first.parent.iterdir()) == ["t.heads.safetensors", "t.safetensors"]


def test_files_that_are_not_files_are_named_as_what_they_are(tiny_catalog, tmp_path, capsys):
    """Issue 26 items 11 and 12: a FIFO, a folder or a /dev/zero link given as a checkpoint or weights file was
    reported as "does not exist" (or a read would block or never end); a --catalog whose build.json is a list
    was a traceback."""
    from evals.encoders import load_encoder
    from slotmim.checkpoint import read_checkpoint
    from slotmim.cli import main
    from slotmim.export import create_timm_backbone
    from slotmim_core.errors import UserError

    os.mkfifo(tmp_path / "fifo.pt")
    (tmp_path / "zero.pt").symlink_to("/dev/zero")
    (tmp_path / "folder.pt").mkdir()
    cases = {"fifo.pt": "is a FIFO", "zero.pt": "is a link to /dev/zero, a character device",
             "folder.pt": "is a folder"}
    for name, kind in cases.items():
        path = tmp_path / name
        for load, what in [(read_checkpoint, "checkpoint"), (create_timm_backbone, "exported backbone"),
                           (lambda p: load_encoder(f"timm:{ARCH}@{p}", img_size=64), "weights file")]:
            with pytest.raises(UserError) as info:
                load(path)
            assert f"{what} {path} {kind}" in str(info.value), str(info.value)
    catalog = tmp_path / "cat"
    shutil.copytree(tiny_catalog.parent, catalog)
    (catalog / "build.json").write_text("[1, 2]")
    out = tmp_path / "run"
    assert main(["--catalog", str(catalog), *TINY, "--batch-size", "8", "--max-steps", "1", "--out", str(out)]) == 2
    line = _one_line_exit_2(subprocess.CompletedProcess([], 2, "", capsys.readouterr().err))
    assert "build.json: expected a JSON object" in line and not out.exists()
