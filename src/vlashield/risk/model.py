"""The multi-objective risk head (the paper's §3.4): temporal CNN per layer, cross-layer attention, heads.

Input: for each captured site s, a window of W steps of its pooled activations, (B, W, D_s). Each site is
standardised with statistics fitted on the training split (stored as buffers), projected to C channels,
and run through a shared temporal CNN (kernel 3, dilations 1, 2, 4 over the window) whose output at the
window's last step is the site's token. The L site tokens, plus a layer embedding, go through
cross-layer self-attention; a learned query attends over them to give the fused vector, projected to
the embedding z_t (``z_dim``, 256 by default). With ``time_input`` (past the paper; off by default, as chosen
on validation: docs/results.md) the episode step t enters too: Fourier features of t / ``time_scale`` are
embedded and added to the fused vector before z_t, since whether failure is within H steps depends on
how much of the episode is left (a stalled episode's point of no return comes late).
Three outputs branch from z_t:

- ``logit``: binary risk; p_t is the head's calibration map (``calibration``, fitted on validation and
  stored in ``risk_head.json``: ``vlashield.risk.calibration``) applied to it, sigmoid(logit) until fitted;
- ``log_ttf``: predicted time to failure, as log(1 + TTF in steps);
- ``z``: the embedding itself, trained with the supervised NT-Xent loss (positives: same failure type).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vlashield.risk.calibration import IsotonicCalibrator, TemperatureScaler

__all__ = ["RiskHead", "RiskHeadConfig"]


@dataclass
class RiskHeadConfig:
    sites: dict[str, int] = field(default_factory=dict)  # captured site -> width, in input order
    window: int = 16  # W steps of history (activations change once per action chunk, every 4 steps)
    channels: int = 64  # C: per-site token width
    z_dim: int = 256
    heads: int = 4
    attention_layers: int = 1
    dropout: float = 0.3
    horizon: int = 30  # H of the labels the head was trained on (steps)
    time_input: bool = False  # also read the episode step t (steps since reset); off: chosen on val
    time_scale: int = 200  # steps that map to 1.0 in the time features (set from the training episodes)
    causal: bool = False  # causal convolutions reaching 15 steps back instead of centred ones reaching 8
    policy_fingerprint: str = ""  # the policy whose activations it reads

    def validate(self) -> None:
        if not self.sites:
            raise ValueError("RiskHeadConfig.sites is empty: name the captured sites and their widths")
        if self.window < 1 or self.channels % self.heads:
            raise ValueError("window must be >= 1 and channels divisible by heads")
        if self.time_scale < 1:
            raise ValueError(f"time_scale must be >= 1 step, got {self.time_scale}")


class TemporalCNN(nn.Module):
    """(B, W, C) -> (B, C): residual dilated 1-D convolutions over time, read out at the last step.

    Centred convolutions (zero padding on both sides; the default) make the last step's output depend on
    the last ``receptive_field`` = 1 + 1 + 2 + 4 = 8 steps only; causal ones (``causal``: padding on the
    left only, each step sees itself and the past) on the last 1 + 2 (1 + 2 + 4) = 15. ``forward``
    convolves just those (the same output as over the whole window, at a fraction of the cost). In eval
    mode it goes further and computes each layer only at the steps that reach the last one (centred: 4, 2
    and 1 of the 8; the taps gathered and applied as one matrix product): the same output to float
    rounding, about a third of the arithmetic (the shield's per-step cost). Training convolves the crop
    whole, so that dropout draws what it always drew.
    """

    DILATIONS = (1, 2, 4)

    def __init__(self, channels: int, dropout: float, causal: bool = False):
        super().__init__()
        self.causal = causal
        self.convs = nn.ModuleList(
            nn.Conv1d(channels, channels, kernel_size=3, dilation=d, padding=0 if causal else d)
            for d in self.DILATIONS
        )
        self.norm = nn.LayerNorm(channels)
        self.drop = nn.Dropout(dropout)
        self.receptive_field = 1 + (2 if causal else 1) * sum(self.DILATIONS)
        self._plans: dict[int, tuple[list[int], list[tuple[torch.Tensor, torch.Tensor]]]] = {}

    @property
    def _conv_layers(self) -> list[nn.Conv1d]:
        return cast("list[nn.Conv1d]", list(self.convs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x[:, -self.receptive_field :]  # (B, R, C), R <= receptive_field
        if not self.training:
            return self._last_step(h)
        h = h.transpose(1, 2)
        for conv in self._conv_layers:
            inputs = F.pad(h, (2 * conv.dilation[0], 0)) if self.causal else h
            h = h + self.drop(F.gelu(conv(inputs)))
        return self.norm(h[:, :, -1])

    def _taps(self, dilation: int) -> tuple[int, int, int]:
        """The input offsets of a kernel's three taps, in weight order."""
        return (-2 * dilation, -dilation, 0) if self.causal else (-dilation, 0, dilation)

    def _plan(self, length: int) -> tuple[list[int], list[tuple[torch.Tensor, torch.Tensor]]]:
        """For a crop of ``length`` steps: the steps the first layer reads, and per layer the rows of its
        (zero row + inputs) that each needed output's taps gather, (n_out, 3), and the rows of its
        inputs that the residual adds, (n_out,). A tap outside the crop reads the zero row (the padding)."""
        needed = [[length - 1]]  # the steps each layer's output is needed at, the last layer's first
        for dilation in reversed(self.DILATIONS):
            outputs = needed[0]
            taps = {p + o for p in outputs for o in self._taps(dilation) if 0 <= p + o < length}
            needed.insert(0, sorted(taps | set(outputs)))
        plan = []
        for dilation, inputs, outputs in zip(self.DILATIONS, needed[:-1], needed[1:], strict=True):
            row = {p: i + 1 for i, p in enumerate(inputs)}  # row 0: the zero row
            gather = [[row.get(p + o, 0) for o in self._taps(dilation)] for p in outputs]
            plan.append((torch.tensor(gather), torch.tensor([row[p] - 1 for p in outputs])))
        return needed[0], plan

    def _last_step(self, h: torch.Tensor) -> torch.Tensor:
        """The eval-mode forward on the crop (B, R, C): only the steps that reach the last one."""
        if h.shape[1] not in self._plans:
            self._plans[h.shape[1]] = self._plan(h.shape[1])
        reads, plan = self._plans[h.shape[1]]
        if len(reads) < h.shape[1]:
            h = h[:, reads]
        for conv, (gather, residual) in zip(self._conv_layers, plan, strict=True):
            taps = F.pad(h, (0, 0, 1, 0))[:, gather].flatten(2)  # (B, n_out, 3C), tap-major
            weight = conv.weight.permute(0, 2, 1).flatten(1)  # (C, 3C), tap-major like ``taps``
            h = h[:, residual] + F.gelu(F.linear(taps, weight, conv.bias))
        return self.norm(h[:, -1])


class TimeEmbedding(nn.Module):
    freqs: torch.Tensor  # a buffer
    """(B,) episode steps -> (B, C): an MLP over [u, sin(pi k u), cos(pi k u)], u = step / scale, k = 1..4."""

    def __init__(self, channels: int, scale: int):
        super().__init__()
        self.scale = scale
        self.register_buffer("freqs", torch.pi * torch.arange(1, 5, dtype=torch.float32), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(9, channels), nn.GELU(), nn.Linear(channels, channels))

    def forward(self, step: torch.Tensor) -> torch.Tensor:
        u = (step.float() / self.scale)[:, None]
        return self.mlp(torch.cat([u, torch.sin(u * self.freqs), torch.cos(u * self.freqs)], dim=1))


class RiskHead(nn.Module):
    def __init__(self, cfg: RiskHeadConfig):
        super().__init__()
        cfg.validate()
        self.config = cfg
        c = cfg.channels
        self.site_names = list(cfg.sites)
        for i, width in enumerate(cfg.sites.values()):
            self.register_buffer(f"mean_{i}", torch.zeros(width))
            self.register_buffer(f"std_{i}", torch.ones(width))
        self.inputs = nn.ModuleList(nn.Linear(width, c) for width in cfg.sites.values())
        self.temporal = TemporalCNN(c, cfg.dropout, cfg.causal)
        self.layer_embed = nn.Parameter(torch.randn(len(cfg.sites), c) * 0.02)
        block = nn.TransformerEncoderLayer(
            c, cfg.heads, 2 * c, cfg.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.cross_layer = nn.TransformerEncoder(block, cfg.attention_layers, enable_nested_tensor=False)
        self.query = nn.Parameter(torch.randn(1, 1, c) * 0.02)
        self.pool = nn.MultiheadAttention(c, cfg.heads, batch_first=True)
        self.time = TimeEmbedding(c, cfg.time_scale) if cfg.time_input else None
        self.to_z = nn.Sequential(nn.LayerNorm(c), nn.Linear(c, cfg.z_dim))
        self.risk_out = nn.Linear(cfg.z_dim, 1)
        self.ttf_out = nn.Linear(cfg.z_dim, 1)
        self.calibration: TemperatureScaler | IsotonicCalibrator | None = None  # logit -> p_t

    def set_standardisation(self, means: dict[str, torch.Tensor], stds: dict[str, torch.Tensor]) -> None:
        for i, site in enumerate(self.site_names):
            getattr(self, f"mean_{i}").copy_(means[site])
            getattr(self, f"std_{i}").copy_(stds[site].clamp_min(1e-4))

    def check_inputs(self, windows: dict[str, torch.Tensor], step: torch.Tensor | None = None) -> None:
        """Refuse inputs whose site set, widths or window length differ from the config, naming them,
        and a missing, misshapen or negative ``step`` for a head that reads the episode step."""
        if self.time is not None:
            batch = len(next(iter(windows.values()))) if windows else 0
            if step is None:
                raise ValueError("this risk head reads the episode step too (time_input): pass step, (B,)")
            if step.shape != (batch,) or not torch.isfinite(step.float()).all() or (step < 0).any():
                raise ValueError(
                    f"step must be (B,) = ({batch},) finite steps >= 0, got shape {tuple(step.shape)}"
                )
        if list(windows) != self.site_names:
            raise ValueError(f"risk head reads sites {self.site_names} (in this order), got {list(windows)}")
        for site, x in windows.items():
            want = (self.config.window, self.config.sites[site])
            if x.ndim != 3 or tuple(x.shape[1:]) != want:
                raise ValueError(
                    f"site {site}: expected windows (B, {want[0]}, {want[1]}), got {tuple(x.shape)}"
                )
        # a sum is finite when every term is (fast); only a sum that is not is looked into, site by site
        if not torch.isfinite(torch.stack([x.double().sum() for x in windows.values()]).sum()):
            for site, x in windows.items():
                if not torch.isfinite(x).all():
                    raise ValueError(f"site {site}: activations hold NaN or inf")

    def forward(
        self, windows: dict[str, torch.Tensor], step: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """windows: site -> (B, W, D_site), step: (B,) steps since reset (read with ``time_input``)
        -> {"logit": (B,), "log_ttf": (B,), "z": (B, z_dim)}."""
        self.check_inputs(windows, step)
        reach = None if self.training else -self.temporal.receptive_field  # eval: only the steps it reads
        projected = [
            self.inputs[i](
                (windows[site][:, reach:] - getattr(self, f"mean_{i}")) / getattr(self, f"std_{i}")
            )
            for i, site in enumerate(self.site_names)
        ]  # L x (B, W or, in eval, the receptive field, C); the temporal CNN is shared: one batch
        tokens = self.temporal(torch.cat(projected)).unflatten(0, (len(projected), -1))  # (L, B, C)
        h = self.cross_layer(tokens.transpose(0, 1) + self.layer_embed)  # (B, L, C)
        fused, _ = self.pool(self.query.expand(len(h), -1, -1), h, h, need_weights=False)
        fused = fused[:, 0] if self.time is None else fused[:, 0] + self.time(step)
        z = self.to_z(fused)
        return {
            "logit": self.risk_out(z)[:, 0],
            "log_ttf": self.ttf_out(z)[:, 0],
            "z": z,
        }

    def calibrated(self, logit: np.ndarray) -> np.ndarray:
        """p_t (N,) from logits (N,): the calibration map, or sigmoid(logit) before one is fitted."""
        if self.calibration is None:
            return 1.0 / (1.0 + np.exp(-np.asarray(logit, dtype=np.float64)))
        return self.calibration.predict_proba(logit)

    def risk(self, windows: dict[str, torch.Tensor], step: torch.Tensor | None = None) -> np.ndarray:
        """Calibrated probability of failure within H steps: (B,)."""
        with torch.no_grad():
            return self.calibrated(self(windows, step)["logit"].double().numpy())
