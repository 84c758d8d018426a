"""Result files: the one JSON format every evaluation writes and ``slotmim-eval report`` reads.

A result file (schema ``slotmim-eval/result/v1``, documented in docs/evals.md) is a JSON object::

    {"schema": "slotmim-eval/result/v1", "kind": "objectness", "created": "...Z",
     "encoder": {...Encoder.describe()...}, "config": {...}, "details": {...},
     "records": [{"kind": "objectness", "encoder": "timm:vit_small_patch16_224@dino.pth",
                  "method": "dino", "pretrain_dataset": "coco-plus", "task": "voc2012-val",
                  "seed": null, "metric": "jaccard", "value": 42.5, "unit": "percent",
                  "num_items": 1449}, ...]}

Records are flat and self-contained (each repeats encoder/method/dataset), so the report needs nothing else.
For hand-written or foreign results the reader also accepts a bare list of records, a single record
object, or JSON Lines with one record per line.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Optional

from evals.errors import EvalInputError
from slotmim_core.atomic import write_json_atomic

SCHEMA = "slotmim-eval/result/v1"
REQUIRED_FIELDS = ("kind", "encoder", "metric", "value")
STRING_FIELDS = ("kind", "encoder", "metric", "method", "pretrain_dataset", "task", "unit", "encoder_id", "run_config")
# Identity of the evaluated encoder, copied from Encoder.describe() into every record: encoder_id (architecture +
# digest of the backbone tensors: a run and its export are one encoder) and run_config (digest of the training
# config without its seed: the pre-training seeds of one recipe share it).
IDENTITY_FIELDS = ("encoder_id", "run_config")
GROUP_FIELDS = ("kind", "encoder", "method", "pretrain_dataset", "task", "seed", "metric")
KNOWN_UNITS = ("percent", "fraction", "count", "seconds")


UNKNOWN = "unknown"


def infer_method(encoder_info: dict) -> str:
    """Default method label: what the weights file states (its format and metadata: a slotmim-train checkpoint
    or export, the CVMI-Lab SlotMIM, DINO, iBOT and MAE formats), random-init for unweighted timm, else
    ``unknown`` -- never a guess from the file name (DINO's and iBOT's files are both ``checkpoint.pth``)."""
    if encoder_info.get("method"):
        return str(encoder_info["method"])
    if not encoder_info.get("weights"):
        return "random-init"
    return UNKNOWN


def make_record(
    kind: str,
    encoder: str,
    metric: str,
    value: float,
    *,
    method: str,
    pretrain_dataset: str,
    task: str,
    seed: Optional[int] = None,
    unit: str = "percent",
    **extra: Any,
) -> dict:
    record = {
        "kind": kind,
        "encoder": encoder,
        "method": method,
        "pretrain_dataset": pretrain_dataset,
        "task": task,
        "seed": seed,
        "metric": metric,
        "value": None if value is None or (isinstance(value, float) and math.isnan(value)) else float(value),
        "unit": unit,
    }
    record.update(extra)
    return record


def write_result(
    path: Path | str,
    kind: str,
    records: list[dict],
    *,
    encoder_info: Optional[dict] = None,
    config: Optional[dict] = None,
    details: Optional[dict] = None,
) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "schema": SCHEMA,
        "kind": kind,
        "created": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "encoder": encoder_info or {},
        "config": config or {},
        "details": details or {},
        "records": records,
    }
    identity = {k: (encoder_info or {}).get(k) for k in IDENTITY_FIELDS if (encoder_info or {}).get(k)}
    records = [{**identity, **record} for record in records]  # each record names the encoder it measured
    payload["records"] = records
    for record in records:
        validate_record(record, path)
    # strict JSON: NaN/Infinity are not JSON, so a non-finite number is stored as null
    write_json_atomic(path, _plain(payload), indent=2, sort_keys=False, default=_json_default)
    return path


def _plain(obj):
    """``obj`` with NumPy/torch scalars as Python numbers and non-finite floats as None."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if hasattr(obj, "item") and getattr(obj, "ndim", 1) == 0:
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _json_default(obj):
    if hasattr(obj, "item"):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def validate_record(record: Any, where: Path | str) -> dict:
    if not isinstance(record, dict):
        raise EvalInputError(f"{where}: a result record must be a JSON object, got {type(record).__name__}")
    missing = [f for f in REQUIRED_FIELDS if f not in record]
    if missing:
        raise EvalInputError(f"{where}: result record lacks {', '.join(missing)} (see docs/evals.md for the schema)")
    for field in STRING_FIELDS:
        value = record.get(field)
        if value is not None and not isinstance(value, str):
            raise EvalInputError(f"{where}: record field {field!r} must be a string, got a {type(value).__name__}")
    value = record["value"]
    if isinstance(value, bool) or (value is not None and not isinstance(value, (int, float))):
        raise EvalInputError(f"{where}: record value for {record['metric']!r} must be a number or null, got {value!r}")
    seed = record.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise EvalInputError(f"{where}: record seed must be an integer or null, got {seed!r}")
    return record


def read_records(path: Path | str) -> list[dict]:
    """Records of one result file (any of the accepted shapes), each tagged with its ``source_file``."""
    path = Path(path)
    text = path.read_text()
    try:
        payload = json.loads(text)
    except json.JSONDecodeError:
        try:
            payload = [json.loads(line) for line in text.splitlines() if line.strip()]
        except json.JSONDecodeError as exc:
            raise EvalInputError(f"{path} is neither JSON nor JSON Lines ({exc.msg} at line {exc.lineno})") from None
    if isinstance(payload, dict) and "records" in payload:
        records = payload["records"]
        if not isinstance(records, list):
            raise EvalInputError(f"{path}: 'records' must be a list")
    elif isinstance(payload, dict):
        records = [payload]
    elif isinstance(payload, list):
        records = payload
    else:
        raise EvalInputError(f"{path}: expected a result object, a list of records or JSON Lines")
    out = []
    for record in records:
        validate_record(record, path)
        record = dict(record)
        for field, default in (("method", UNKNOWN), ("pretrain_dataset", UNKNOWN), ("task", ""), ("unit", "")):
            if record.get(field) in (None, ""):
                record[field] = default  # absent or null: the same as not stated
        record.setdefault("seed", None)
        record["source_file"] = str(path)
        out.append(record)
    return out


def collect_result_files(paths: Iterable[Path | str]) -> list[Path]:
    """Result files named directly, or found recursively (``*.json``, ``*.jsonl``) under folders."""
    files: list[Path] = []
    for item in paths:
        item = Path(item)
        if item.is_dir():
            files.extend(sorted(p for p in item.rglob("*") if p.suffix in (".json", ".jsonl") and p.is_file()))
        elif item.is_file():
            files.append(item)
        else:
            raise EvalInputError(f"result path {item} does not exist; pass result JSON files or folders holding them")
    return files


def load_all_records(paths: Iterable[Path | str]) -> tuple[list[dict], list[str]]:
    """(records, skipped) over the files. A file that is not a result file (build.json, a training run's
    metrics.jsonl, a result file with a malformed record) is skipped with its reason, never fatal: the report
    says how many and which."""
    records, skipped = [], []
    for path in collect_result_files(paths):
        try:
            payload_head = path.read_text()[:4096]
        except (OSError, UnicodeDecodeError):
            skipped.append(f"{path} (unreadable)")
            continue
        if path.suffix == ".json" and '"schema"' in payload_head and SCHEMA not in payload_head:
            skipped.append(f"{path} (other schema)")
            continue
        try:
            records.extend(read_records(path))
        except EvalInputError as exc:
            reason = "not a result file" if SCHEMA not in payload_head else str(exc).split(": ", 1)[-1]
            skipped.append(f"{path} ({reason})")
    return records, skipped
