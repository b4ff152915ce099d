"""Failure-domain routing: is the failure under way action-expert-domain or vision-encoder-upstream, and
so which site (and actuator) can fix it?

The paper's Phase 3 boundary: a correction at an action-expert layer can help where the damage enters the
action expert's own inputs (action noise, joint noise) and not where it enters before the vision encoder
(blur, viewpoint). :class:`DomainRouter` classifies the active domain from a step's site records (the
pooled activations of expert and vision sites, each standardised with its training mean and spread) by
logistic regression, trained on the steps of failed perturbed episodes heading to failure (y = 1,
t <= t_f) labelled with their perturbation's stage (``Perturbation.stage``); the regularisation C is
chosen on validation steps by log loss. :meth:`DomainRouter.route` sends a step to the site that
``routes`` names for its predicted domain.

Saved as ``DIR/router.json`` (config, sites and widths) and ``DIR/router.safetensors`` (means, spreads,
coefficients).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlashield.config import config_from_dict, config_to_dict, load_artifact, save_artifact
from vlashield.envs.perturbations import ACTION_EXPERT, FAMILIES, VISION_UPSTREAM

__all__ = [
    "DOMAINS",
    "DomainRouter",
    "RouterConfig",
    "domain_labels",
    "fit_router",
    "routing_quality",
    "routing_steps",
]

DOMAINS = (ACTION_EXPERT, VISION_UPSTREAM)  # class 0, class 1
SCHEMA = "vlashield.router"
STEP_SETS = ("perturbed_steps", "heading_to_failure")


@dataclass
class RouterConfig:
    sites: tuple[str, ...] = ()  # the sites it reads (): every site it is fit on
    routes: dict[str, str] = field(
        default_factory=lambda: {ACTION_EXPERT: "expert.layer.8", VISION_UPSTREAM: "vision.out"}
    )
    c_grid: tuple[float, ...] = (0.01, 0.1, 1.0)
    steps: str = "perturbed_steps"  # fit_router's training steps (routing_steps)

    def validate(self) -> None:
        if self.steps not in STEP_SETS:
            raise ValueError(f"steps must be one of {STEP_SETS}, got {self.steps!r}")
        if set(self.routes) != set(DOMAINS):
            raise ValueError(
                f"routes must name a site for each domain {list(DOMAINS)}, got {sorted(self.routes)}"
            )
        if not self.c_grid or min(self.c_grid) <= 0:
            raise ValueError("c_grid needs positive values")


def domain_labels(families: Sequence[str]) -> np.ndarray:
    """(N,) 0 for an action-expert-domain family, 1 for a vision-upstream one (ValueError otherwise)."""
    stages = {f: FAMILIES[f].stage for f in FAMILIES}
    bad = sorted({f for f in families if stages.get(f) not in DOMAINS})
    if bad:
        raise ValueError(f"families {bad} have no failure domain (nominal, or unknown)")
    return np.array([DOMAINS.index(stages[f]) for f in families], dtype=np.int64)


class DomainRouter:
    """``fit(acts, domain, val_acts, val_domain)`` -> ``p_upstream(records)`` / ``route(record)``."""

    def __init__(self, config: RouterConfig | None = None):
        self.config = config or RouterConfig()
        self.config.validate()
        self.widths: dict[str, int] = {}
        self._mean = self._std = self._coef = np.zeros(0)
        self._intercept = 0.0
        self.val_loss = float("nan")  # the chosen C's validation log loss (after fit)

    @property
    def sites(self) -> list[str]:
        return list(self.widths)

    def _inputs(self, acts: Mapping[str, np.ndarray]) -> np.ndarray:
        missing = [s for s in self.sites if s not in acts]
        if missing:
            raise ValueError(f"records lack sites {missing}; the router reads {self.sites}")
        parts = []
        for site in self.sites:
            x = np.asarray(acts[site], dtype=np.float64)
            x = x[None] if x.ndim == 1 else x
            if x.ndim != 2 or x.shape[1] != self.widths[site]:
                raise ValueError(f"site {site}: records must be (N, {self.widths[site]}), got {x.shape}")
            if not np.isfinite(x).all():
                raise ValueError(f"site {site}: activations hold NaN or inf")
            parts.append(x)
        return (np.concatenate(parts, axis=1) - self._mean) / self._std

    def fit(
        self,
        acts: Mapping[str, np.ndarray],
        domain: np.ndarray,
        val_acts: Mapping[str, np.ndarray],
        val_domain: np.ndarray,
    ) -> DomainRouter:
        """``acts`` site -> (N, D) records and ``domain`` (N,) in {0, 1}; C by the validation log loss."""
        from sklearn.linear_model import LogisticRegression

        sites = list(self.config.sites) or list(acts)
        self.widths = {s: int(np.asarray(acts[s]).shape[1]) for s in sites}
        domain, val_domain = np.asarray(domain), np.asarray(val_domain)
        if len(set(domain.tolist())) < 2:
            raise ValueError("the router needs training steps of both domains")
        raw = np.concatenate([np.asarray(acts[s], dtype=np.float64) for s in sites], axis=1)
        self._mean, self._std = raw.mean(0), np.maximum(raw.std(0), 1e-6)
        x, xv = self._inputs(acts), self._inputs(val_acts)
        best: tuple[float, LogisticRegression] | None = None
        for c in self.config.c_grid:
            clf = LogisticRegression(C=c, max_iter=5000).fit(x, domain)
            p = np.clip(clf.predict_proba(xv)[:, 1], 1e-12, 1 - 1e-12)
            loss = -np.mean(val_domain * np.log(p) + (1 - val_domain) * np.log(1 - p))
            if best is None or loss < best[0]:
                best = (loss, clf)
        assert best is not None  # c_grid is not empty (validated)
        self.val_loss = float(best[0])
        self._coef, self._intercept = best[1].coef_[0], float(best[1].intercept_[0])
        return self

    def p_upstream(self, acts: Mapping[str, np.ndarray]) -> np.ndarray:
        """P(vision-upstream domain) per record: (N,)."""
        if not self.widths:
            raise RuntimeError("the router is not fitted")
        return 1.0 / (1.0 + np.exp(-(self._inputs(acts) @ self._coef + self._intercept)))

    def route(self, record: Mapping[str, np.ndarray]) -> tuple[str, str]:
        """(domain, site) for one step's record (site -> (D,))."""
        domain = DOMAINS[int(self.p_upstream(record)[0] >= 0.5)]
        return domain, self.config.routes[domain]

    def save_pretrained(self, folder: str | Path) -> None:
        import torch

        arrays = {
            "mean": self._mean,
            "std": self._std,
            "coef": self._coef,
            "intercept": np.array([self._intercept]),
        }
        meta = {"schema": SCHEMA, "config": config_to_dict(self.config), "widths": self.widths}
        save_artifact(folder, "router", {k: torch.from_numpy(v) for k, v in arrays.items()}, meta)

    @classmethod
    def from_pretrained(cls, folder: str | Path) -> DomainRouter:
        try:
            tensors, meta = load_artifact(folder, "router", "router")
            if meta.get("schema") != SCHEMA:
                raise ValueError(f"schema {meta.get('schema')!r} is not {SCHEMA!r}")
        except (OSError, ValueError) as err:
            raise ValueError(f"{folder} holds no readable router ({err})") from err
        router = cls(config_from_dict(RouterConfig, meta["config"]))
        router.widths = {s: int(w) for s, w in meta["widths"].items()}
        router._mean, router._std, router._coef = (tensors[k].numpy() for k in ("mean", "std", "coef"))
        router._intercept = float(tensors["intercept"][0])
        return router


def routing_quality(router: DomainRouter, acts: Mapping[str, Any], domain: np.ndarray) -> dict[str, Any]:
    """Accuracy and AUC of the router's domain on labelled records."""
    from sklearn.metrics import roc_auc_score

    p = router.p_upstream(acts)
    domain = np.asarray(domain)
    return {
        "steps": len(domain),
        "accuracy": float(((p >= 0.5) == (domain == 1)).mean()),
        "auc": float(roc_auc_score(domain, p)) if len(set(domain.tolist())) == 2 else None,
        "upstream_fraction": float(domain.mean()),
    }


def routing_steps(data: Any, which: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """A split's (site -> (N, D) records, (N,) domain) over ``which`` steps of its perturbed episodes:
    every step (``perturbed_steps``) or the failed episodes' steps heading to failure
    (``heading_to_failure``: y = 1, t <= t_f, where a shield's entries fall)."""
    from vlashield.correction.classes import class_masks

    if which not in STEP_SETS:
        raise ValueError(f"step set {which!r} is not one of {STEP_SETS}")
    family = data.per_step("family")
    keep = family != "nominal"
    if which == "heading_to_failure":
        keep &= class_masks(data)["failure"]
    return {s: a[keep] for s, a in data.acts.items()}, domain_labels(family[keep])


def site_sets(sites: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """The site sets a router may read: ``expert``, ``vision`` and ``all`` (those ``sites`` have)."""
    expert = tuple(s for s in sites if s.startswith("expert."))
    vision = tuple(s for s in sites if s.startswith("vision."))
    sets = {"expert": expert, "vision": vision, "all": expert + vision}
    return {name: group for name, group in sets.items() if group}


def fit_router(dataset: Any, config: RouterConfig | None = None) -> tuple[DomainRouter, dict[str, Any]]:
    """A router fit on ``dataset``'s training split (``config.steps``), its C and (when ``config.sites``
    is empty) its site set chosen on val by log loss; returns it and the validation figures per set."""
    from vlashield.risk.data import load_split

    config = config or RouterConfig()
    splits = {name: load_split(dataset, name) for name in ("train", "val")}
    train, val = (routing_steps(splits[n], config.steps) for n in ("train", "val"))
    candidates = {"given": tuple(config.sites)} if config.sites else site_sets(dataset.sites)
    routes = set(config.routes.values())
    if not routes <= set(dataset.sites):
        raise ValueError(f"{dataset.path} lacks the route sites {sorted(routes - set(dataset.sites))}")
    fitted, figures = {}, {}
    for name, sites in candidates.items():
        router = DomainRouter(dataclasses.replace(config, sites=sites)).fit(*train, *val)
        fitted[name] = router
        figures[name] = routing_quality(router, *val) | {
            "sites": list(sites),
            "val_log_loss": router.val_loss,
        }
    chosen = min(fitted, key=lambda n: fitted[n].val_loss)
    return fitted[chosen], {"chosen": chosen, "steps": config.steps, "val": figures}
