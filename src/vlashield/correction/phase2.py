"""Phase 2 stages, one function per command, reading a split rollout dataset and a Phase 1 run folder.

``run_fit_subspace`` (``vla-shield fit-subspace``), on the **training** episodes only:

1. the PCA subspace U_k of the correction site (default: the injection site Phase 1 chose);
2. conceptors in U_k coordinates per behavioural class and failure type, at one aperture (given, or
   Jaeger's rule on the site's training states), saved with the subspace as ``RUN/corrector/``;
3. Figure 4: conceptor quota by captured layer and class, each layer's activations z-scored with its
   training statistics and its aperture chosen by the same rule, every class cut to the same number of
   steps; and the eigenvalue spectra of the site's conceptors.

The classes' steps are :mod:`vlashield.correction.classes`'; a class with too few gets no conceptor
(listed under ``skipped``).

``run_train_flow`` (``vla-shield train-flow``) trains the residual flow and its controls on the
corrector's training states, conditioned on the run's risk head (:mod:`vlashield.correction.training`).

``run_potent`` (``vla-shield potent``) runs the frozen policy on held-out (validation) episodes,
re-played from their seeds, and records the Jacobian of the action chunk with respect to the site at
every third new chunk (:mod:`vlashield.correction.potent`); the potent basis is added to the corrector
and the fractions of the site's and of U_k's training variance that lie in it go to ``potent``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from vlashield.config import config_to_dict
from vlashield.correction import plots
from vlashield.correction.classes import MIN_STEPS, class_masks
from vlashield.correction.conceptors import Conceptor, choose_aperture
from vlashield.correction.configuration_correction import CorrectionConfig
from vlashield.correction.corrector import Corrector, open_corrector
from vlashield.correction.potent import JacobianRecorder, potent_basis, variance_fraction
from vlashield.correction.subspace import PCASubspace
from vlashield.correction.training import ROLES, FlowConfig, flow_states, save_flow, train_flow
from vlashield.io import atomic_write_text, read_metrics, update_metrics
from vlashield.policies.base import SitePolicy
from vlashield.risk.data import StepData, load_split
from vlashield.risk.training import load_risk_head, predict
from vlashield.rollout.dataset import RolloutDataset

__all__ = [
    "format_rate",
    "held_out_episodes",
    "layer_quotas",
    "phase2_markdown",
    "rescue_table",
    "run_fit_subspace",
    "run_potent",
    "run_train_flow",
    "write_phase2_summary",
]


def _conceptors(states: np.ndarray, masks: dict[str, np.ndarray], aperture: float) -> dict[str, Conceptor]:
    return {n: Conceptor(aperture).fit(states[m]) for n, m in masks.items() if m.sum() >= MIN_STEPS}


def _equal_size(masks: dict[str, np.ndarray], seed: int = 0) -> tuple[dict[str, np.ndarray], int]:
    """Every class with >= MIN_STEPS steps cut to the same number of steps (the smallest class's),
    drawn at random: a correlation matrix estimated from fewer steps has a more spread spectrum and a
    lower quota, so unequal class sizes alone would order the quotas."""
    rng = np.random.default_rng(seed)
    kept = {n: np.flatnonzero(m) for n, m in masks.items() if m.sum() >= MIN_STEPS}
    size = min(len(i) for i in kept.values())
    out = {}
    for name, rows in kept.items():
        mask = np.zeros_like(masks[name])
        mask[rng.choice(rows, size, replace=False)] = True
        out[name] = mask
    return out, size


def layer_quotas(data: StepData, masks: dict[str, np.ndarray]) -> dict[str, Any]:
    """Figure 4's figures: per captured site, its aperture and each class's quota at equal class sizes
    (``masks``: class -> (N,) step mask of ``data``; classes under MIN_STEPS steps are left out)."""
    equal, size = _equal_size(masks)
    out: dict[str, Any] = {"steps_per_class": size, "layers": {}}
    for site, h in data.acts.items():
        z = (h - h.mean(0)) / np.maximum(h.std(0), 1e-4)
        aperture = choose_aperture(z)
        quotas = {n: c.quota_ for n, c in _conceptors(z, equal, aperture).items()}
        out["layers"][site] = {"aperture": aperture, "quota": quotas}
    return out


def run_fit_subspace(
    dataset: RolloutDataset, run: str | Path, cfg: CorrectionConfig | None = None
) -> dict[str, Any]:
    """Fit and save the corrector's subspace and conceptors; Figure 4; metrics under ``subspace`` and
    ``conceptor_quota``."""
    cfg = cfg or CorrectionConfig()
    cfg.validate()
    run = Path(run)
    site = cfg.site or read_metrics(run, "injection_site", "vla-shield probe")["site"]
    if site not in dataset.sites:
        raise ValueError(f"{dataset.path} holds no activations of {site!r}; it has {list(dataset.sites)}")
    train = load_split(dataset, "train")
    masks = class_masks(train)
    subspace = PCASubspace(cfg.n_components).fit(train.acts[site])
    states = subspace.project(train.acts[site])
    aperture = cfg.aperture or choose_aperture(states)
    conceptors = _conceptors(states, masks, aperture)
    corrector = Corrector(
        cfg,
        site,
        dataset.manifest["policy_fingerprint"],
        subspace,
        aperture,
        {n: c.C_ for n, c in conceptors.items()},
    )
    corrector.save_pretrained(run / "corrector")
    layers = layer_quotas(train, masks)
    plots.plot_conceptor_quota(
        layers["layers"], layers["steps_per_class"], run / "figure4_conceptor_quota.png"
    )
    plots.plot_spectra(
        {n: c.eigenvalues_ for n, c in conceptors.items()}, site, run / "conceptor_spectra.png"
    )
    m = update_metrics(
        run,
        {
            "subspace": {
                "site": site,
                "n_components": cfg.n_components,
                "explained_variance": float(subspace.explained_variance_ratio_.sum()),
                "aperture": aperture,
                "aperture_rule": "given" if cfg.aperture else "Jaeger 2014 (max d|C|^2 / d log aperture)",
                "train_steps": {n: int(m.sum()) for n, m in masks.items()},
                "quota": {n: c.quota_ for n, c in conceptors.items()},
                "skipped": sorted(set(masks) - set(conceptors)),
            },
            "conceptor_quota": layers,
        },
    )
    write_phase2_summary(run, m)
    return m


def held_out_episodes(dataset: RolloutDataset, per_task: int, seed: int = 0) -> list[dict[str, Any]]:
    """``per_task`` validation episodes of every task, drawn at random (seeded), in task order."""
    val = dataset.split_episodes("val")
    rng = np.random.default_rng(seed)
    out = []
    for task in sorted({e["task"] for e in val}):
        rows = sorted((e for e in val if e["task"] == task), key=lambda e: e["id"])
        out += [rows[i] for i in sorted(rng.choice(len(rows), min(per_task, len(rows)), replace=False))]
    return out


def run_potent(
    dataset: RolloutDataset,
    run: str | Path,
    policy: SitePolicy,
    per_task: int = 2,
    energy: float = 0.99,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """The potent / null split at the corrector's site over held-out states; metrics under ``potent``."""
    from vlashield.rollout.episode import EpisodeEnvs, run_episode

    run = Path(run)
    corrector = open_corrector(dataset, run, policy)
    site = corrector.site
    recorder = JacobianRecorder(policy, site)
    episodes = held_out_episodes(dataset, per_task)
    envs = EpisodeEnvs(policy)
    for i, e in enumerate(episodes):
        run_episode(envs(e["task"], e["variant"]), recorder, int(e["seed"]))
        if progress is not None:
            progress(i + 1, len(episodes))
    basis, eigenvalues = potent_basis(recorder.jacobians, energy)
    cov = np.cov(load_split(dataset, "train", sites=[site]).acts[site].T)
    u = corrector.subspace.basis_
    corrector.potent_basis = basis
    corrector.save_pretrained(run / "corrector")
    plots.plot_potent_spectrum(eigenvalues, basis.shape[1], site, run / "potent_spectrum.png")
    m = update_metrics(
        run,
        {
            "potent": {
                "site": site,
                "energy": energy,
                "rank": basis.shape[1],
                "width": len(cov),
                "states": len(recorder.jacobians),
                "episodes": [e["id"] for e in episodes],
                "eigenvalues": eigenvalues,
                "variance_fraction_site": variance_fraction(basis, cov),
                "variance_fraction_subspace": variance_fraction(basis, u @ (u.T @ cov @ u) @ u.T),
            }
        },
    )
    write_phase2_summary(run, m)
    return m


def run_train_flow(
    dataset: RolloutDataset,
    run: str | Path,
    cfg: FlowConfig | None = None,
    roles: tuple[str, ...] = ROLES,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """The residual flow and its controls (Table 4) on the corrector's training states, conditioned on
    the run's risk head; each saved as ``RUN/corrector/flow_<role>``, figures under ``flows``."""
    run = Path(run)
    cfg = cfg or FlowConfig()
    fingerprint = dataset.manifest["policy_fingerprint"]
    corrector = open_corrector(dataset, run)
    head = load_risk_head(run, fingerprint)
    tasks = sorted({e["task"] for e in dataset.episodes})
    states: dict[str, Any] = {}
    site_std: np.ndarray | None = None
    for split in ("train", "val"):
        data = load_split(dataset, split)
        if site_std is None:  # the training split's, for both
            site_std = np.maximum(data.acts[corrector.site].std(0), 1e-4)
        z = predict(head, data)["z"]
        states[split] = flow_states(data, z, corrector, tasks, head.config.window, site_std)
    assert site_std is not None  # set from the training split
    path = run / "metrics.json"
    flows = (json.loads(path.read_text()) if path.exists() else {}).get("flows", {})  # other roles kept
    norms: dict[str, np.ndarray] = {}
    for role in roles:
        role_cfg = dataclasses.replace(cfg, role=role)
        report = None if progress is None else (lambda done, total, role=role: progress(role, done, total))
        conditioner, flow, figures, norms[role] = train_flow(
            role_cfg, states["train"], states["val"], corrector, report
        )
        dims = {
            "k": flow.dim,
            "cond_dim": flow.cond_dim,
            "z_dim": states["train"].z.shape[1],
            "n_types": len(set(states["train"].failure_type)),
            "window": list(states["train"].window.shape[1:]),
        }
        meta = {
            "config": config_to_dict(role_cfg),
            "site": corrector.site,
            "policy_fingerprint": fingerprint,
            "tasks": tasks,
            "failure_types": sorted(set(states["train"].failure_type)),
            "dims": dims,
            "site_std": site_std.tolist(),
            "figures": figures,
        }
        save_flow(run / "corrector", conditioner, flow, meta)
        flows[role] = figures | {"train_states": len(states["train"].a)}
    plots.plot_residual_norms(norms, states["val"], corrector, run / "flow_residual_norms.png")
    m = update_metrics(run, {"flows": flows})
    write_phase2_summary(run, m)
    return m


def format_rate(r: dict[str, Any]) -> str:
    """A rate with its Wilson interval and counts, "n/a (0/0)" when nothing was counted."""
    if not r["n"]:
        return "n/a (0/0)"
    return f"{r['rate']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}] ({r['hits']}/{r['n']})"


def rescue_table(summary: dict[str, Any]) -> str:
    """Rescue and harm rates per role or arm of a rescue summary, as text."""
    lines = [f"{'role':13s} {'rescue (failed points)':>30s} {'harm (successful points)':>30s}"]
    for role, entry in summary.items():
        if isinstance(entry, dict) and "rescue" in entry:
            harm = format_rate(entry["harm"]) if "harm" in entry else "-"
            lines.append(f"{role:13s} {format_rate(entry['rescue']):>30s} {harm:>30s}")
    return "\n".join(lines)


def phase2_markdown(m: dict[str, Any]) -> str:
    """The Phase 2 section of ``summary.md``: subspace, potent split, Table 4, the rescue table."""
    lines = ["## Phase 2", ""]
    if "subspace" in m:
        s = m["subspace"]
        lines.append(
            f"- Subspace at **{s['site']}**: {s['n_components']} components explain "
            f"{s['explained_variance']:.3f} of the training variance; aperture {s['aperture']:.3g}; quotas "
            + ", ".join(f"{n} {q:.2f}" for n, q in s["quota"].items())
            + " (Figure 4: figure4_conceptor_quota.png)."
        )
    if "potent" in m:
        p = m["potent"]
        lines.append(
            f"- Potent space: {p['rank']} of {p['width']} directions reach the action (99% of mean J^T J "
            f"over {p['states']} held-out states), holding {p['variance_fraction_site']:.2f} of the site's "
            "variance."
        )
    if "flows" in m:
        lines += ["", "Table 4 (validation states heading into failure; norms in activation units):", ""]
        lines += ["| role | val loss | residual norm | norm of the 8-sample mean | cosine with the target |"]
        lines += ["|---|---|---|---|---|"]
        for role, f in m["flows"].items():
            lines.append(
                f"| {role} | {f['val_loss']:.3f} | {f['residual_norm']:.2f} | "
                f"{f['mean_residual_norm']:.2f} | {f['direction_cosine']:.2f} |"
            )
    if "rescue" in m:
        r = m["rescue"]
        budget = r["config"]["budget"]
        lines += ["", f"Oracle-trigger rescue test (test split, correction on for {budget} steps):", ""]
        lines += [
            "| branch | rescue (failed episodes' points) | harm (successful episodes' points) |",
            "|---|---|---|",
        ]
        for role in (*r["config"]["roles"], "expert"):
            harm = format_rate(r[role]["harm"]) if "harm" in r[role] else "-"
            lines.append(f"| {role} | {format_rate(r[role]['rescue'])} | {harm} |")
    return "\n".join(lines) + "\n"


def write_phase2_summary(run: Path, m: dict[str, Any]) -> None:
    """Replace the Phase 2 section of ``RUN/summary.md`` (the Phase 1 part, if any, is kept)."""
    path = run / "summary.md"
    before = path.read_text().split("\n## Phase 2\n")[0].rstrip("\n") + "\n\n" if path.exists() else ""
    atomic_write_text(path, before + phase2_markdown(m))
