"""Training the risk head on a rollout dataset's train split, early-stopped on its validation split.

A run folder holds ``risk_head.safetensors`` (weights, standardisation), ``risk_head.json`` (the
:class:`RiskHeadConfig`: sites, widths, window, policy fingerprint; and the calibration map once
``calibrate`` has fitted one, null before), ``train_config.json`` and
``train_log.csv`` (epoch, train and validation loss per term, validation AUC, seconds). The weights
judged and kept are an exponential moving average of the trained ones (``ema_decay`` per batch), which
settles the epoch-to-epoch swings of a head fitted on a few hundred episodes; the checkpoint is the
epoch with the lowest validation BCE (total validation loss for a run without BCE), files are replaced
atomically.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from sklearn.metrics import roc_auc_score

from vlashield.config import config_from_dict, config_to_dict, load_artifact, save_artifact
from vlashield.fitting import fit_early_stopped
from vlashield.io import atomic_write_text, write_json
from vlashield.risk.calibration import calibrator_from_dict
from vlashield.risk.data import StepData, window_indices
from vlashield.risk.losses import bce_loss, nt_xent_loss, ttf_loss
from vlashield.risk.model import RiskHead, RiskHeadConfig

__all__ = ["LOSSES", "RiskTrainConfig", "load_risk_head", "predict", "save_risk_head", "train_risk_head"]

LOSSES = ("bce", "ttf", "ntxent")


@dataclass
class RiskTrainConfig:
    head: RiskHeadConfig = field(default_factory=RiskHeadConfig)  # sites are filled from the data
    losses: tuple[str, ...] = LOSSES
    weights: dict[str, float] = field(default_factory=lambda: {"bce": 1.0, "ttf": 0.5, "ntxent": 0.5})
    ntxent_temperature: float = 0.1
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 0.05
    max_epochs: int = 30
    patience: int = 5  # epochs without a better checkpoint (see ``selected_on``) before stopping
    ema_decay: float = 0.995  # per-batch moving average of the weights, the ones judged and kept; 0: off
    # loss weight of steps after the failure point t_f (BCE and TTF): 1 trains on the aftermath as on
    # the steps before it, 0 masks it out, so the head learns what precedes failure, not what follows
    post_failure_weight: float = 0.0  # chosen on val (`vla-shield select-risk`; docs/risk.md)
    seed: int = 0
    threads: int = 1
    curves: str = "csv"  # "csv", or also "tensorboard" / "wandb" (offline), if installed

    def validate(self) -> None:
        bad = [name for name in self.losses if name not in LOSSES]
        if bad or not self.losses:
            raise ValueError(f"losses must be a non-empty subset of {LOSSES}, got {list(self.losses)}")
        missing = [name for name in self.losses if name not in self.weights]
        if missing:
            raise ValueError(f"no weight for loss(es) {missing}; weights: {self.weights}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not 0.0 <= self.post_failure_weight <= 1.0:
            raise ValueError(f"post_failure_weight must be in [0, 1], got {self.post_failure_weight}")
        if self.curves not in ("csv", "tensorboard", "wandb"):
            raise ValueError(f"curves must be csv, tensorboard or wandb, got {self.curves!r}")

    @property
    def selected_on(self) -> str:
        """The validation figure that picks the checkpoint: the risk loss the gate will threshold
        (``val_bce``), or the total loss for a run trained without BCE (Run D)."""
        return "val_bce" if "bce" in self.losses else "val_loss"


def _batch(
    data: StepData, index: np.ndarray, window: int, starts: np.ndarray
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """The head's inputs for steps ``index``: windows (site -> (B, W, D)) and episode steps (B,)."""
    rows = window_indices(index, starts, window)
    windows = {site: torch.from_numpy(arr[rows]) for site, arr in data.acts.items()}
    return windows, torch.from_numpy(data.step[index].astype(np.int64))


def _losses(
    cfg: RiskTrainConfig, out: dict[str, torch.Tensor], data: StepData, index: np.ndarray, weights: np.ndarray
):
    y = torch.from_numpy(data.y[index])
    w = torch.from_numpy(weights[index])
    terms = {}
    if "bce" in cfg.losses:
        terms["bce"] = bce_loss(out["logit"], y, w)
    if "ttf" in cfg.losses:
        terms["ttf"] = ttf_loss(out["log_ttf"], torch.from_numpy(data.ttf[index]), w)
    if "ntxent" in cfg.losses:
        labels = torch.from_numpy(data.failure_type[index].astype(np.int64))
        terms["ntxent"] = nt_xent_loss(out["z"], labels, cfg.ntxent_temperature)
    total = sum(cfg.weights[k] * v for k, v in terms.items())
    return total, terms


@torch.no_grad()
def predict(head: RiskHead, data: StepData, batch_size: int = 1024) -> dict[str, np.ndarray]:
    """Per-step outputs over ``data``: ``logit``, ``p`` (calibrated), ``ttf`` (steps), ``z`` (N, z_dim)."""
    head.eval()
    starts = data.starts
    parts: dict[str, list[np.ndarray]] = {"logit": [], "log_ttf": [], "z": []}
    for a in range(0, len(data), batch_size):
        index = np.arange(a, min(a + batch_size, len(data)))
        out = head(*_batch(data, index, head.config.window, starts))
        for key in parts:
            parts[key].append(out[key].numpy())
    res = {key: np.concatenate(v) for key, v in parts.items()}
    res["p"] = head.calibrated(res["logit"])
    res["ttf"] = np.expm1(np.maximum(res.pop("log_ttf"), 0.0))
    return res


def _evaluate(head: RiskHead, cfg: RiskTrainConfig, data: StepData, seed: int) -> dict[str, float]:
    """Validation loss (per term, over fixed seeded batches) and AUC of the risk logit."""
    head.eval()
    starts = data.starts
    weights = data.loss_weights(cfg.post_failure_weight)
    order = np.random.default_rng(seed).permutation(len(data))
    sums: dict[str, float] = {}
    logits = []
    with torch.no_grad():
        for a in range(0, len(order), cfg.batch_size):
            index = order[a : a + cfg.batch_size]
            out = head(*_batch(data, index, cfg.head.window, starts))
            total, terms = _losses(cfg, out, data, index, weights)
            for k, v in {"loss": total, **terms}.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(index)
            logits.append(out["logit"].numpy())
    metrics = {f"val_{k}": v / len(order) for k, v in sums.items()}
    y = data.y[order]
    both = len(np.unique(y)) == 2
    metrics["val_auc"] = float(roc_auc_score(y, np.concatenate(logits))) if both else float("nan")
    return metrics


def _standardisation(data: StepData) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    means = {s: torch.from_numpy(a.mean(0)) for s, a in data.acts.items()}
    stds = {s: torch.from_numpy(a.std(0)) for s, a in data.acts.items()}
    return means, stds


class _Curves:
    """Training curves: always CSV in the run folder; also TensorBoard or W&B (offline) when asked."""

    def __init__(self, run: Path, kind: str, config: dict):
        self.path, self.kind = run / "train_log.csv", kind
        self.rows: list[dict[str, float]] = []
        self.writer: Any = None  # a SummaryWriter or a wandb run
        if kind == "tensorboard":
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as err:
                raise RuntimeError(
                    "curves='tensorboard' needs the tensorboard package: pip install tensorboard"
                ) from err
            self.writer = SummaryWriter(str(run / "tensorboard"))
        elif kind == "wandb":
            try:
                import wandb
            except ImportError as err:
                raise RuntimeError("curves='wandb' needs the wandb package: pip install wandb") from err
            self.writer = wandb.init(mode="offline", dir=str(run), config=config, reinit=True)

    def log(self, row: dict[str, float]) -> None:
        self.rows.append(row)
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=list(row))
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(self.path, text.getvalue())
        if self.kind == "tensorboard":
            for k, v in row.items():
                if k != "epoch":
                    self.writer.add_scalar(k, v, int(row["epoch"]))
        elif self.kind == "wandb":
            self.writer.log(row)

    def close(self) -> None:
        if self.kind == "tensorboard":
            self.writer.close()
        elif self.kind == "wandb":
            self.writer.finish()


def train_risk_head(
    cfg: RiskTrainConfig,
    train: StepData,
    val: StepData,
    run_dir: str | Path,
    *,
    policy_fingerprint: str = "",
    progress: Callable[[int, int], None] | None = None,
) -> RiskHead:
    """Fit a risk head on ``train``, early-stopped on ``val``; saves the best epoch into ``run_dir``."""
    cfg.validate()
    if train.sites != val.sites:
        raise ValueError(f"train and validation data hold different sites: {train.sites} vs {val.sites}")
    longest = max(int(e["length"]) for e in train.episodes)  # the episode horizon, in practice
    cfg = dataclasses.replace(
        cfg,
        head=dataclasses.replace(
            cfg.head, sites=train.sites, policy_fingerprint=policy_fingerprint, time_scale=longest
        ),
    )
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    write_json(run / "train_config.json", config_to_dict(cfg))
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    head = RiskHead(cfg.head)
    head.set_standardisation(*_standardisation(train))
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    starts = train.starts
    weights = train.loss_weights(cfg.post_failure_weight)
    curves = _Curves(run, cfg.curves, config_to_dict(cfg))
    started = time.time()
    averaged = None
    if cfg.ema_decay:
        ema_fn = torch.optim.swa_utils.get_ema_multi_avg_fn(cfg.ema_decay)
        averaged = torch.optim.swa_utils.AveragedModel(head, multi_avg_fn=ema_fn)
    judged = head if averaged is None else cast(RiskHead, averaged.module)
    rows: dict[int, dict[str, Any]] = {}  # epoch -> its curve row: training means, validation figures

    def train_epoch(epoch: int) -> None:
        head.train()
        order = rng.permutation(len(train))
        sums: dict[str, float] = {}
        n_batches = 0
        for a in range(0, len(order) - cfg.batch_size + 1, cfg.batch_size):
            index = order[a : a + cfg.batch_size]
            out = head(*_batch(train, index, cfg.head.window, starts))
            total, terms = _losses(cfg, out, train, index, weights)
            opt.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(head.parameters(), 1.0)
            opt.step()
            if averaged is not None:
                averaged.update_parameters(head)
            for k, v in {"loss": total, **terms}.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            n_batches += 1
        rows[epoch] = {"epoch": epoch, **{f"train_{k}": v / max(1, n_batches) for k, v in sums.items()}}

    def validate(epoch: int) -> float:
        row = rows[epoch] | _evaluate(judged, cfg, val, cfg.seed)
        row["seconds"] = round(time.time() - started, 1)
        curves.log(row)
        return row[cfg.selected_on]

    try:
        fit_early_stopped(
            train_epoch,
            validate,
            lambda epoch: save_risk_head(judged, run),
            max_epochs=cfg.max_epochs,
            patience=cfg.patience,
            progress=progress,
        )
    finally:
        curves.close()
    return load_risk_head(run)


def save_risk_head(head: RiskHead, run_dir: str | Path) -> None:
    calibration = None if head.calibration is None else head.calibration.to_dict()
    meta = {"config": config_to_dict(head.config), "calibration": calibration}
    save_artifact(run_dir, "risk_head", head.state_dict(), meta)


def load_risk_head(run_dir: str | Path, policy_fingerprint: str | None = None) -> RiskHead:
    """Load a saved risk head; with ``policy_fingerprint``, refuse one made for another policy."""
    run = Path(run_dir)
    state, meta = load_artifact(run, "risk_head", "risk head")
    try:
        cfg = config_from_dict(RiskHeadConfig, meta["config"])
        calibration = None if meta.get("calibration") is None else calibrator_from_dict(meta["calibration"])
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{run / 'risk_head.json'} is corrupt or not a risk-head config ({err})") from err
    if policy_fingerprint is not None and cfg.policy_fingerprint != policy_fingerprint:
        raise ValueError(
            f"{run} is a risk head for policy {cfg.policy_fingerprint or '(unknown)'}, "
            f"not for this policy ({policy_fingerprint})"
        )
    head = RiskHead(cfg)
    try:
        head.load_state_dict(state)
    except RuntimeError as err:
        raise ValueError(f"{run}: risk_head.safetensors does not match risk_head.json: {err}") from err
    head.calibration = calibration
    return head.eval()
