"""Corrections learned from recoveries: trained on what the scripted expert does from the states the frozen
policy fails from (:mod:`vlashield.recovery.data`), back-propagating through the frozen policy.

Condition c = [the site's record of the policy's own chunk at the state, in U_k coordinates and
standardised on train; the task one-hot]. U_k: the top-k principal directions of the training points'
records of the site (:class:`~vlashield.correction.subspace.PCASubspace`); with ``potent``, of their part
in the site's potent space (:mod:`vlashield.correction.potent`: the span of the chunk's Jacobians at
``potent_points`` train points, k cut to its rank where smaller). Kinds:

- ``residual`` (the paper's form): delta = bound(U_k f_theta(c), max_norm), added to the site at every
  token and denoising step, so the chunk A(delta) is decoded through the frozen action expert
  (:class:`~vlashield.policies.hooked.ChunkDecoder`, the same injection path as acting);
- ``action_head`` (the residual-policy baseline, same data and condition): A = own chunk + g_theta(c), a
  correction of the actions themselves, clipped to [-1, 1].

Both are an MLP (``hidden``, two layers) whose last layer starts at zero (no correction: the policy's own
chunk). Loss over the executed part of the chunk (its first n_action_steps actions):
mean over recoverable failing points (the expert succeeds from them) of ||A - a_expert||^2 +
``safe_weight`` * mean over safe points of ||A - A_own||^2 + ``l2`` * ||f||^2; early-stopped on the
validation points' loss. The ``random`` control of the rescue test draws, per chunk, a direction uniform
on U_k's sphere with the residual's norm at that state.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from vlashield.config import config_from_dict, config_to_dict, load_artifact, save_artifact
from vlashield.correction.potent import potent_basis
from vlashield.correction.subspace import PCASubspace
from vlashield.fitting import BestState, fit_early_stopped
from vlashield.policies.base import SitePolicy, chunk_decoder
from vlashield.recovery.data import RecoveryData

__all__ = ["KINDS", "BehaviourConfig", "RecoveryCorrection", "site_jacobians", "train_correction"]

KINDS = ("residual", "action_head")


@dataclass
class BehaviourConfig:
    kind: str = "residual"  # residual | action_head (module doc)
    site: str = "expert.layer.4"
    n_components: int = 48  # k
    max_norm: float | None = None  # bound on |U_k f| (activation units); None = 95th pct of |record - mean|
    hidden: int = 256
    safe_weight: float = 1.0
    l2: float = 1e-4
    batch_size: int = 64
    lr: float = 1e-3
    max_epochs: int = 40
    patience: int = 5
    seed: int = 0
    potent: bool = False  # U_k within the site's potent space (Jacobians at ``potent_points`` train points)
    potent_points: int = 48

    def validate(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if self.safe_weight < 0 or self.l2 < 0:
            raise ValueError("safe_weight and l2 must be >= 0")


class _Head(nn.Module):
    """c -> out: Linear, GELU, Linear, GELU, Linear (the last at zero); c standardised by buffers."""

    c_mean: torch.Tensor
    c_std: torch.Tensor

    def __init__(self, k: int, tasks: int, hidden: int, out: int):
        super().__init__()
        self.register_buffer("c_mean", torch.zeros(k))
        self.register_buffer("c_std", torch.ones(k))
        self.net = nn.Sequential(
            nn.Linear(k + tasks, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, out),
        )
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def forward(self, a: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([(a - self.c_mean) / self.c_std, task], dim=1))


class RecoveryCorrection:
    """A trained correction (``kind``) with its subspace; :meth:`chunk` is what acting asks of it."""

    def __init__(self, cfg: BehaviourConfig, subspace: PCASubspace, head: _Head, tasks: list[str],
                 max_norm: float, n_action_steps: int, meta: dict[str, Any] | None = None):  # fmt: skip
        self.config, self.subspace, self.head, self.tasks = cfg, subspace, head.eval(), list(tasks)
        self.max_norm, self.n_action_steps, self.meta = float(max_norm), int(n_action_steps), meta or {}
        self._basis = torch.as_tensor(subspace.basis_, dtype=torch.float32)  # (D, k)

    @property
    def site(self) -> str:
        return self.config.site

    def condition(self, records: np.ndarray, tasks: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Records (N, D) of the site and the tasks -> (U_k coordinates (N, k), task one-hot (N, T))."""
        unknown = sorted(set(tasks) - set(self.tasks))
        if unknown:
            raise ValueError(f"the correction was trained on tasks {self.tasks}, not {unknown}")
        a = torch.as_tensor(self.subspace.project(records), dtype=torch.float32)
        onehot = torch.as_tensor([[float(t == u) for u in self.tasks] for t in tasks])
        return a, onehot

    def delta(self, a: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """residual: bound(U_k f(c)) (N, D), differentiable."""
        lifted = self.head(a, task) @ self._basis.T
        norm = lifted.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return lifted * torch.clamp(self.max_norm / norm, max=1.0)

    def correct(
        self, decoder: Callable[[torch.Tensor | None], torch.Tensor], own: torch.Tensor,
        a: torch.Tensor, task: torch.Tensor,
    ) -> torch.Tensor:  # fmt: skip
        """The corrected chunks (N, chunk, A): ``decoder(delta)`` decodes with delta at the site."""
        if self.config.kind == "residual":
            return decoder(self.delta(a, task))
        shift = self.head(a, task).reshape(own.shape[0], self.n_action_steps, own.shape[-1])
        return (own + _pad(shift, own.shape[1])).clamp(-1.0, 1.0)

    @torch.no_grad()
    def chunk(self, policy: SitePolicy, obs: dict[str, Any], task: str,
              random_key: tuple[int, ...] | None = None) -> tuple[np.ndarray, float]:  # fmt: skip
        """The corrected chunk (chunk, A) for ``obs`` at the policy's current step, and |delta| (0 for
        the action head): the policy's own chunk is computed first (its site record is the condition).
        ``random_key``: the random control, a direction uniform on U_k's sphere with the residual's norm,
        drawn from that key's stream."""
        with policy.read([self.site]) as capture:
            own = policy.predict_action_chunk(obs)[0]
        record = capture.latest()[self.site][:1].numpy()
        a, onehot = self.condition(record, [task])
        if self.config.kind == "action_head":
            shift = _pad(self.head(a, onehot).reshape(1, self.n_action_steps, -1), own.shape[0])[0]
            return np.clip(own + shift.double().numpy(), -1.0, 1.0), 0.0
        delta = self.delta(a, onehot)[0]
        norm = float(delta.norm())
        if random_key is not None:
            rng = np.random.default_rng(np.random.SeedSequence(list(random_key)))
            direction = rng.normal(size=self.subspace.n_components)
            lifted = self.subspace.lift(direction[None] / np.linalg.norm(direction))[0] * norm
            delta = torch.as_tensor(lifted, dtype=torch.float32)
        with policy.write(self.site, delta):
            return policy.predict_action_chunk(obs)[0], norm

    def save_pretrained(self, folder: str | Path) -> None:
        tensors = {f"head.{k}": v for k, v in self.head.state_dict().items()}
        tensors |= {"subspace.mean": torch.from_numpy(self.subspace.mean_),
                    "subspace.basis": torch.from_numpy(self.subspace.basis_)}  # fmt: skip
        meta = self.meta | {
            "config": config_to_dict(self.config), "tasks": self.tasks, "max_norm": self.max_norm,
            "n_action_steps": self.n_action_steps, "width": int(self.subspace.mean_.shape[0]),
        }  # fmt: skip
        save_artifact(folder, f"recovery_{self.config.kind}", tensors, meta)

    @classmethod
    def from_pretrained(
        cls, folder: str | Path, kind: str, policy: SitePolicy | None = None
    ) -> RecoveryCorrection:
        """Load ``folder/recovery_<kind>``; with ``policy``, refuse one made for another policy or site."""
        tensors, meta = load_artifact(folder, f"recovery_{kind}", f"{kind} correction")
        try:
            cfg = config_from_dict(BehaviourConfig, meta["config"])
            subspace = PCASubspace(cfg.n_components)
            subspace.mean_ = tensors["subspace.mean"].double().numpy()
            subspace.basis_ = tensors["subspace.basis"].double().numpy()
            chunk = meta["chunk_shape"]
            out = cfg.n_components if cfg.kind == "residual" else meta["n_action_steps"] * chunk[1]
            head = _Head(cfg.n_components, len(meta["tasks"]), cfg.hidden, out)
            head.load_state_dict({k[5:]: v for k, v in tensors.items() if k.startswith("head.")})
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{folder}/recovery_{kind}.json does not match its weights ({err})") from err
        if policy is not None:
            if meta.get("policy_fingerprint") != policy.fingerprint():
                raise ValueError(f"{folder}/recovery_{kind} was trained for another policy than this one")
            if cfg.site not in policy.sites or policy.sites[cfg.site].width != meta["width"]:
                raise ValueError(f"{folder}/recovery_{kind} corrects {cfg.site} ({meta['width']} wide), "
                                 "which this policy does not have at that width")  # fmt: skip
        return cls(cfg, subspace, head, meta["tasks"], meta["max_norm"], meta["n_action_steps"], meta)


def _mean(values: torch.Tensor | None, mask: torch.Tensor) -> float | None:
    return float(values[mask].mean()) if values is not None and bool(mask.any()) else None


def _pad(shift: torch.Tensor, length: int) -> torch.Tensor:
    """A shift of the executed actions (N, n, A) padded with zeros to the chunk's length (N, length, A)."""
    return torch.cat([shift, shift.new_zeros(shift.shape[0], length - shift.shape[1], shift.shape[2])], 1)


def _encoded(data: RecoveryData, policy: SitePolicy, rows: np.ndarray) -> dict[str, torch.Tensor]:
    """The ChunkDecoder's per-observation tensors of ``rows``, concatenated (computed once, no grad)."""
    parts = [policy.encode(data.observation(i, policy.observation.cameras)) for i in rows]
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def site_jacobians(data: RecoveryData, policy: SitePolicy, site: str, rows: np.ndarray) -> list[np.ndarray]:
    """d chunk / d delta at ``site`` for each point of ``rows``, at its own stored noise:
    (chunk_size * action_dim, D) each (``SitePolicy.chunk_jacobian``; the policy's state is set to the
    point's seed and step and put back)."""
    saved, out = policy.get_state(), []
    try:
        for i in rows:
            policy.set_state(data.policy_state(i))
            out.append(policy.chunk_jacobian(data.observation(i, policy.observation.cameras), site))
    finally:
        policy.set_state(saved)
    return out


def train_correction(
    data: RecoveryData,
    policy: SitePolicy,
    cfg: BehaviourConfig,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[RecoveryCorrection, dict[str, Any]]:
    """Fit one kind on the train points of ``data``, early-stopped on val (module doc); returns the
    correction and its figures (losses, the executed-part error to the expert and to the own chunk on
    val, |delta|)."""
    cfg.validate()
    decoder = chunk_decoder(policy)  # refuses a policy without one before any work
    if cfg.site not in data.sites:
        raise ValueError(f"{data.path} holds records of {list(data.sites)}, not of {cfg.site!r}")
    if not policy.sites[cfg.site].per_denoise_step:
        raise ValueError(f"{cfg.site} is not an action-expert site: the residual acts in the expert")
    torch.manual_seed(cfg.seed)
    started = time.time()
    records = data.arrays[f"site.{cfg.site}"].astype(np.float64)
    usable = np.asarray([r["kind"] == "safe" or bool(r["expert_success"]) for r in data.rows])
    train, val = (np.intersect1d(data.select(s), np.flatnonzero(usable)) for s in ("train", "val"))
    if len(train) == 0 or len(val) == 0:
        raise ValueError(f"{data.path} needs recoverable or safe points in both train and val")
    model, potent_rank = _new_correction(data, policy, cfg, records, train)
    cfg, head, n_exec = model.config, model.head, model.n_action_steps
    a_all, task_all = model.condition(records, [r["task"] for r in data.rows])
    with torch.no_grad():
        head.c_mean.copy_(a_all[train].mean(0))
        head.c_std.copy_(a_all[train].std(0).clamp_min(1e-4))
    failing = torch.as_tensor([r["kind"] == "failing" for r in data.rows])
    target = torch.as_tensor(np.where(failing[:, None, None].numpy(), data.arrays["expert_chunk"],
                                      data.arrays["own_chunk"]))[:, :n_exec]  # fmt: skip
    own = torch.as_tensor(data.arrays["own_chunk"])
    noise = torch.as_tensor(data.arrays["noise"])
    encoded = {s: _encoded(data, policy, rows) for s, rows in (("train", train), ("val", val))}

    def loss_of(rows: np.ndarray, enc: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        def decode(delta):
            with policy.write(cfg.site, delta):
                return decoder.decode(enc, noise[rows])

        chunk = model.correct(decode, own[rows], a_all[rows], task_all[rows])[:, :n_exec]
        err = ((chunk - target[rows]) ** 2).sum(dim=(1, 2))
        fail = failing[rows]
        parts = {"failing": err[fail].mean() if fail.any() else err.new_zeros(()),
                 "safe": err[~fail].mean() if (~fail).any() else err.new_zeros(())}  # fmt: skip
        f = head(a_all[rows], task_all[rows])
        total = parts["failing"] + cfg.safe_weight * parts["safe"] + cfg.l2 * (f**2).sum(1).mean()
        return total, {k: float(v.detach()) for k, v in parts.items()}

    stopped, history = _fit_head(head, loss_of, train, val, encoded, cfg, progress)
    best, best_epoch = stopped.best_score, stopped.best_epoch
    parts = {k: history[best_epoch - 1][f"val_{k}"] for k in ("failing", "safe")}  # the kept epoch's
    with torch.no_grad():
        zero = ((own[val][:, :n_exec] - target[val]) ** 2).sum(dim=(1, 2))
        norms = model.delta(a_all[val], task_all[val]).norm(dim=1) if cfg.kind == "residual" else None
    fail_val = failing[val]
    figures = {
        "train_points": len(train), "val_points": len(val), "best_epoch": best_epoch, "val_loss": best,
        "val_failing_error": parts["failing"], "val_safe_change": parts["safe"],
        "val_failing_error_uncorrected": _mean(zero, fail_val),
        "delta_norm_failing": _mean(norms, fail_val),
        "delta_norm_safe": _mean(norms, ~fail_val),
        "max_norm": model.max_norm,
        "explained_variance": float(model.subspace.explained_variance_ratio_.sum()),
        "potent_rank": potent_rank, "n_components": cfg.n_components,
        "history": history, "seconds": round(time.time() - started, 1),
    }  # fmt: skip
    model.meta["figures"] = {k: v for k, v in figures.items() if k != "history"}
    return model, figures


def _fit_head(
    head: nn.Module,
    loss_of: Callable[[np.ndarray, dict[str, torch.Tensor]], tuple[torch.Tensor, dict[str, float]]],
    train: np.ndarray,
    val: np.ndarray,
    encoded: dict[str, dict[str, torch.Tensor]],
    cfg: BehaviourConfig,
    progress: Callable[[int, int], None] | None,
):
    """AdamW on ``head`` over shuffled batches of the ``train`` points, early-stopped on the ``val`` loss
    (``loss_of(rows, encoded prefixes)`` -> (loss, its parts)); the best epoch's weights are left in
    ``head`` (eval mode). Returns the stopping record and the per-epoch val history."""
    params = [p for p in head.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    history: list[dict[str, float]] = []

    def train_epoch(epoch: int) -> None:
        head.train()
        order = rng.permutation(len(train))
        for i in range(0, len(order), cfg.batch_size):
            pick = order[i : i + cfg.batch_size]
            enc = {k: v[pick] for k, v in encoded["train"].items()}
            loss, _ = loss_of(train[pick], enc)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

    def validate(epoch: int) -> float:
        head.eval()
        with torch.no_grad():
            val_loss, parts = loss_of(val, encoded["val"])
        history.append(
            {"epoch": epoch, "val_loss": float(val_loss), **{f"val_{k}": v for k, v in parts.items()}}
        )
        return float(val_loss)

    kept = BestState(head)
    stopped = fit_early_stopped(
        train_epoch, validate, kept.keep, max_epochs=cfg.max_epochs, patience=cfg.patience, progress=progress
    )
    kept.restore()
    head.eval()
    return stopped, history


def _new_correction(
    data: RecoveryData, policy: SitePolicy, cfg: BehaviourConfig, records: np.ndarray, train: np.ndarray
) -> tuple[RecoveryCorrection, int | None]:
    """The untrained correction of ``cfg`` on the ``train`` points' site ``records`` (N, D): its
    subspace (within the site's potent space where ``cfg.potent``, whose rank caps ``n_components``), its
    bound (``max_norm``, or the records' 95th-percentile spread), its head; and the potent rank."""
    within, potent_rank = None, None
    if cfg.potent:
        picked = np.random.default_rng(cfg.seed).permutation(train)[: cfg.potent_points]
        within = potent_basis(site_jacobians(data, policy, cfg.site, picked))[0]
        potent_rank = int(within.shape[1])
        cfg = replace(cfg, n_components=min(cfg.n_components, potent_rank))
    subspace = PCASubspace(cfg.n_components).fit(records[train], within)
    max_norm = cfg.max_norm or float(
        np.quantile(np.linalg.norm(records[train] - subspace.mean_, axis=1), 0.95)
    )
    tasks = sorted({data.rows[i]["task"] for i in train})
    n_exec = policy.n_action_steps
    out = cfg.n_components if cfg.kind == "residual" else n_exec * policy.chunk_shape[1]
    head = _Head(cfg.n_components, len(tasks), cfg.hidden, out)
    meta = {"policy_fingerprint": policy.fingerprint(), "chunk_shape": list(policy.chunk_shape),
            "recovery": data.path.name}  # fmt: skip
    return RecoveryCorrection(cfg, subspace, head, tasks, max_norm, n_exec, meta), potent_rank
