"""Per-step test predictions of every head and baseline: one Parquet table, ``RUN/predictions.parquet``.

Columns: ``model`` (risk_head, clock, context, safe_mlp, safe_lstm, linear_probe), ``episode`` (the
episode id ``task|variant|seed``), ``step``, ``y``, ``failure_type`` (name), ``t_f`` (-1 for successes),
``score`` (the model's logit or score, higher = riskier) and ``p`` (calibrated probability, NaN where a
model has none). Every model's rows cover the same test steps in the same order, so intervals and
margins can be recomputed from this file alone. Writes replace one model's rows atomically.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vlashield.io import atomic_write_bytes
from vlashield.risk.data import StepData

__all__ = ["read_predictions", "write_predictions"]

FILE = "predictions.parquet"


def write_predictions(
    run: str | Path, model: str, data: StepData, score: np.ndarray, p: np.ndarray | None = None
) -> None:
    """Store (or replace) ``model``'s per-step ``score`` (N,) and optional ``p`` (N,) over ``data``."""
    score = np.asarray(score, dtype=np.float64)
    if score.shape != (len(data),):
        raise ValueError(f"{model}: {score.shape} scores for {len(data)} steps")
    rows = pa.table(
        {
            "model": pa.array([model] * len(data)),
            "episode": pa.array(data.per_step("id").astype(str)),
            "step": pa.array(data.step.astype(np.int32)),
            "y": pa.array(data.y.astype(np.int8)),
            "failure_type": pa.array(data.type_names().astype(str)),
            "t_f": pa.array(data.per_step("t_f").astype(np.int32)),
            "score": pa.array(score),
            "p": pa.array(np.full(len(data), np.nan) if p is None else np.asarray(p, dtype=np.float64)),
        }
    )
    path = Path(run) / FILE
    if path.exists():
        old = pq.read_table(path)
        keep = np.asarray(old.column("model").to_numpy(zero_copy_only=False) != model)
        rows = pa.concat_tables([old.filter(pa.array(keep)), rows])
    buf = io.BytesIO()
    pq.write_table(rows, buf)
    atomic_write_bytes(path, buf.getvalue())


def read_predictions(run: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """{model: {column: (N,) array}}, every model's steps in the same order (checked)."""
    path = Path(run) / FILE
    if not path.exists():
        raise FileNotFoundError(f"{run} holds no {FILE} (run the baselines and intervals stages)")
    try:
        table = pq.read_table(path).to_pydict()
    except (pa.ArrowInvalid, OSError) as err:
        raise ValueError(f"{path} is corrupt or truncated ({err})") from err
    columns = {k: np.asarray(v) for k, v in table.items()}
    out: dict[str, dict[str, np.ndarray]] = {}
    for model in dict.fromkeys(columns["model"]):
        rows = columns["model"] == model
        out[model] = {k: v[rows] for k, v in columns.items() if k != "model"}
    first = next(iter(out.values()))
    for model, cols in out.items():
        if not (
            np.array_equal(cols["episode"], first["episode"]) and np.array_equal(cols["step"], first["step"])
        ):
            raise ValueError(f"{path}: {model}'s rows cover other steps than the first model's")
    return out
