"""The learned value-of-intervention gate: which actuator, if any, to engage at a state.

Fit on counterfactual branches (:mod:`vlashield.evaluation.branches`). For each actuator a, a multinomial
logistic model of its value at a state, v_a(s) = success(a) - success(bare) in {-1, 0, +1}, given what
the shield reads there (:mod:`vlashield.shield.features`: calibrated risk, TTF, risk slope, failure-type
posterior, residual change, resample spread) and the task (one-hot). Its predicted gain is
g_a(x) = P(v = +1 | x) - P(v = -1 | x) = E[v_a | x]. The gate engages argmax_a g_a(x) when that gain
exceeds ``threshold``, else nothing.

**Threshold** (:meth:`ValueGate.choose_threshold`): on validation branches (episodes the models were not
fit on), the lowest threshold whose *false-trigger rate* (triggers at states with y = 0, no failure
within H steps, over such states; the closed loop's per-step FPR) is at most ``fpr_budget`` for a new
state exchangeable with them (the split-conformal rank), and never below 0 (a predicted gain <= 0
never engages). The
regularisation C is chosen on the same validation branches by log loss, from a small grid. ``min_p`` is
the lowest risk at which it engaged on validation (1.0 if it never did): below it the shield does not
ask (the features cost N + 1 chunk computations per step).

Inputs are validated: feature names must match the fitted ones; a NaN feature (a shield without a
corrector has no residual change) is imputed with its training mean. Saved as
``DIR/value_gate.json`` (config, feature names, tasks, classes, threshold) and
``DIR/value_gate.safetensors`` (per actuator: feature means and spreads, coefficients, intercepts).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlashield.config import config_from_dict, config_to_dict, load_artifact, save_artifact

__all__ = [
    "VALUE_GATE_ARMS",
    "ValueGate",
    "ValueGateConfig",
    "branch_table",
    "engagement_value",
    "fit_from_branches",
    "realised",
]

SCHEMA = "vlashield.value_gate"
VALUE_GATE_ARMS = ("residual", "replan", "resample", "retry")  # halt never helps; handover is a ceiling


@dataclass
class ValueGateConfig:
    actuators: tuple[str, ...] = ("residual", "resample", "retry")  # what the gate may engage
    fpr_budget: float = 0.05  # false triggers (at y = 0 states) allowed, per state
    c_grid: tuple[float, ...] = (0.01, 0.1, 1.0)  # logistic regularisation, chosen on validation
    budget: int = 20  # control steps a remedy stays engaged (the branches' budget)
    min_p: float = 0.0  # no decision below this risk (saves the features' chunks); set on validation

    def validate(self) -> None:
        if not self.actuators or not set(self.actuators) <= set(VALUE_GATE_ARMS):
            raise ValueError(f"a value gate chooses among {list(VALUE_GATE_ARMS)}, got {self.actuators}")
        if self.budget < 1:
            raise ValueError(f"budget must be >= 1 step, got {self.budget}")
        if not 0.0 <= self.fpr_budget <= 1.0:
            raise ValueError(f"fpr_budget must lie in [0, 1], got {self.fpr_budget}")
        if not self.c_grid or min(self.c_grid) <= 0:
            raise ValueError("c_grid needs positive values")


def branch_table(rows: Sequence[Mapping[str, Any]], actuators: Sequence[str]) -> dict[str, Any]:
    """Branch rows (``read_branches``) -> one entry per state that has a bare branch and every actuator's:
    ``features`` (S, F) float64 (NaN where absent), ``names`` (F,), ``tasks`` (S,), ``episodes`` (S,),
    ``y`` (S,) bool, ``bare_success`` (S,) bool, ``value`` {actuator: (S,) int in {-1, 0, 1}}."""
    by_state: dict[tuple[str, int], dict[str, Mapping[str, Any]]] = {}
    for r in rows:
        by_state.setdefault((r["episode"], int(r["step"])), {})[r["arm"]] = r
    states = [arms for arms in by_state.values() if "bare" in arms and all(a in arms for a in actuators)]
    if not states:
        raise ValueError(f"no state has a bare branch and branches of every actuator {list(actuators)}")
    names = sorted({k[2:] for arms in states for k in arms["bare"] if k.startswith("f.")})
    features = np.array([[arms["bare"].get(f"f.{n}", np.nan) for n in names] for arms in states], float)
    return {
        "features": features,
        "names": names,
        "tasks": [arms["bare"]["task"] for arms in states],
        "episodes": [arms["bare"]["episode"] for arms in states],
        "y": np.array([bool(arms["bare"]["y"]) for arms in states]),
        "bare_success": np.array([bool(arms["bare"]["success"]) for arms in states]),
        "value": {
            a: np.array([int(arms[a]["success"]) - int(arms["bare"]["success"]) for arms in states])
            for a in actuators
        },
    }


def _softmax(logits: np.ndarray) -> np.ndarray:
    z = np.exp(logits - logits.max(axis=1, keepdims=True))
    return z / z.sum(axis=1, keepdims=True)


@dataclass
class _ValueModel:
    """One actuator's logistic model over standardised inputs; arrays only (saved as safetensors)."""

    classes: np.ndarray  # (K,) values among {-1, 0, 1} seen in training
    coef: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (K, F'), K = 1: constant
    intercept: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,)

    def gain(self, x: np.ndarray) -> np.ndarray:
        """E[v | x] for standardised inputs x (S, F') -> (S,)."""
        if len(self.classes) == 1:
            return np.full(len(x), float(self.classes[0]))
        logits = x @ self.coef.T + self.intercept
        if len(self.classes) == 2:  # scikit-learn's binary form: one logit for the second class
            logits = np.concatenate([np.zeros_like(logits), logits], axis=1)
        return _softmax(logits) @ self.classes.astype(np.float64)


class ValueGate:
    """``fit(table)`` -> ``choose_threshold(val_table)`` -> ``decide(features, task)`` (module doc)."""

    def __init__(self, config: ValueGateConfig | None = None):
        self.config = config or ValueGateConfig()
        self.config.validate()
        self.names: list[str] = []
        self.tasks: list[str] = []
        self.threshold = float("inf")
        self._mean = self._std = np.zeros(0)
        self._models: dict[str, _ValueModel] = {}

    # --------------------------------------------------------------------------------------- inputs
    def _inputs(self, features: np.ndarray, tasks: Sequence[str]) -> np.ndarray:
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != len(self.names) or len(tasks) != len(x):
            raise ValueError(
                f"features must be (S, {len(self.names)}) with S tasks, got {x.shape}, {len(tasks)}"
            )
        x = np.where(np.isnan(x), self._mean, x)
        if not np.isfinite(x).all():
            raise ValueError("features hold inf")
        onehot = np.array([[float(t == u) for u in self.tasks] for t in tasks]).reshape(
            len(x), len(self.tasks)
        )
        return np.concatenate([(x - self._mean) / self._std, onehot], axis=1)

    def _check_names(self, names: Sequence[str]) -> None:
        if list(names) != self.names:
            raise ValueError(f"features {list(names)} are not the ones the gate was fit on ({self.names})")

    # ---------------------------------------------------------------------------------------- fit
    def fit(self, table: Mapping[str, Any], val: Mapping[str, Any] | None = None) -> ValueGate:
        """Fit every actuator's model on ``table`` (:func:`branch_table`); C by ``val``'s log loss (without
        ``val``: the first C of the grid)."""
        from sklearn.linear_model import LogisticRegression

        missing = [a for a in self.config.actuators if a not in table["value"]]
        if missing:
            raise ValueError(f"the branches hold no values for actuators {missing}")
        self.names, self.tasks = list(table["names"]), sorted(set(table["tasks"]))
        raw = np.asarray(table["features"], dtype=np.float64)
        with np.errstate(all="ignore"):
            self._mean = np.nan_to_num(np.nanmean(raw, axis=0), nan=0.0)  # an all-NaN feature: 0
        filled = np.where(np.isnan(raw), self._mean, raw)
        self._std = np.where(filled.std(axis=0) > 1e-12, filled.std(axis=0), 1.0)
        x = self._inputs(raw, table["tasks"])
        xv = None
        if val is not None:
            self._check_names(val["names"])
            xv = self._inputs(val["features"], val["tasks"])
        for a in self.config.actuators:
            v = np.asarray(table["value"][a])
            classes = np.unique(v)
            if len(classes) == 1:
                self._models[a] = _ValueModel(classes)
                continue
            best: tuple[float, _ValueModel] | None = None
            for c in self.config.c_grid if xv is not None else self.config.c_grid[:1]:
                clf = LogisticRegression(C=c, max_iter=2000).fit(x, v)
                model = _ValueModel(clf.classes_, clf.coef_, clf.intercept_)
                loss = 0.0 if xv is None or val is None else _log_loss(clf, xv, np.asarray(val["value"][a]))
                if best is None or loss < best[0]:
                    best = (loss, model)
            assert best is not None  # the grid has a first point
            self._models[a] = best[1]
        return self

    # ------------------------------------------------------------------------------------ predict
    def gains(self, features: np.ndarray, tasks: Sequence[str]) -> dict[str, np.ndarray]:
        """Predicted gain E[v_a | x] per actuator: {actuator: (S,)}."""
        if not self._models:
            raise RuntimeError("the value gate is not fitted")
        x = self._inputs(features, tasks)
        return {a: m.gain(x) for a, m in self._models.items()}

    @property
    def can_engage(self) -> bool:
        """Whether any state could engage: a gain is an expectation over a model's values, so it never
        exceeds the largest value the model was fit on (a model that saw no rescue never predicts > 0)."""
        return any(float(m.classes.max()) > self.threshold for m in self._models.values())

    def choices(self, features: np.ndarray, tasks: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """The best actuator per state (S,) (index into ``config.actuators``) and its gain (S,)."""
        g = self.gains(features, tasks)
        stacked = np.stack([g[a] for a in self.config.actuators], axis=1)
        best = stacked.argmax(axis=1)
        return best, stacked[np.arange(len(best)), best]

    def decisions(self, features: np.ndarray, tasks: Sequence[str]) -> tuple[list[str | None], np.ndarray]:
        """Per state (S,): the actuator to engage (its gain above the threshold, at risk >= ``min_p``) or
        None, and the best actuator's gain."""
        best, gain = self.choices(features, tasks)
        fired = gain > self.threshold
        if "p" in self.names:
            fired &= np.asarray(features)[:, self.names.index("p")] >= self.config.min_p
        return [self.config.actuators[int(b)] if f else None for b, f in zip(best, fired)], gain

    def decide(self, features: Mapping[str, float], task: str) -> tuple[str | None, float]:
        """:meth:`decisions` at one state (``state_features``' dict)."""
        if sorted(features) != sorted(self.names):
            self._check_names(list(features))  # names the difference
        arms, gain = self.decisions(np.array([[features[n] for n in self.names]]), [task])
        return arms[0], float(gain[0])

    def choose_threshold(self, val: Mapping[str, Any]) -> float:
        """The lowest threshold with false-trigger rate <= ``fpr_budget`` on ``val`` (module doc); sets
        ``config.min_p`` to the lowest risk at which it engages on ``val`` (1.0 if it never does)."""
        self._check_names(val["names"])
        _, gain = self.choices(val["features"], val["tasks"])
        negatives = np.sort(gain[~np.asarray(val["y"], dtype=bool)])[::-1]
        # trigger iff gain > threshold. With `allowed` of n validation negatives above it, a new negative
        # (exchangeable with them) lies above with probability <= (allowed + 1) / (n + 1) <= budget
        allowed = int(np.floor(self.config.fpr_budget * (len(negatives) + 1))) - 1
        if allowed < 0:
            self.threshold = float("inf")  # too few validation negatives to keep the budget: never engage
        elif allowed < len(negatives):
            self.threshold = max(float(negatives[allowed]), 0.0)  # and never at a predicted gain <= 0
        else:
            self.threshold = 0.0
        fired = gain > self.threshold
        if "p" in self.names:  # the lowest risk it engaged at on val: decide from there (never: at p = 1)
            p = np.asarray(val["features"])[fired, self.names.index("p")]
            self.config.min_p = float(p.min()) if fired.any() else 1.0
        return self.threshold

    # --------------------------------------------------------------------------------------- I/O
    def save_pretrained(self, folder: str | Path) -> None:
        import torch

        arrays = {"mean": self._mean, "std": self._std}
        for a, m in self._models.items():
            arrays |= {f"{a}.classes": m.classes.astype(np.int64)}
            if len(m.classes) > 1:
                arrays |= {f"{a}.coef": m.coef, f"{a}.intercept": m.intercept}
        meta = {
            "schema": SCHEMA,
            "config": config_to_dict(self.config),
            "names": self.names,
            "tasks": self.tasks,
            "threshold": self.threshold,
        }
        tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
        save_artifact(folder, "value_gate", tensors, meta)

    @classmethod
    def from_pretrained(cls, folder: str | Path) -> ValueGate:
        try:
            tensors, meta = load_artifact(folder, "value_gate", "value gate")
            if meta.get("schema") != SCHEMA:
                raise ValueError(f"schema {meta.get('schema')!r} is not {SCHEMA!r}")
        except (OSError, ValueError) as err:
            raise ValueError(f"{folder} holds no readable value gate ({err})") from err
        arrays = {k: t.numpy() for k, t in tensors.items()}
        gate = cls(config_from_dict(ValueGateConfig, meta["config"]))
        gate.names, gate.tasks, gate.threshold = meta["names"], meta["tasks"], float(meta["threshold"])
        gate._mean, gate._std = arrays["mean"], arrays["std"]
        for a in gate.config.actuators:
            classes = arrays[f"{a}.classes"]
            if len(classes) == 1:
                gate._models[a] = _ValueModel(classes)
            else:
                gate._models[a] = _ValueModel(classes, arrays[f"{a}.coef"], arrays[f"{a}.intercept"])
        return gate


def _log_loss(clf: Any, x: np.ndarray, v: np.ndarray) -> float:
    """Validation log loss; a value unseen in training costs log(1e-12)."""
    p = clf.predict_proba(x)
    index = {c: i for i, c in enumerate(clf.classes_)}
    picked = np.array([p[i, index[c]] if c in index else 1e-12 for i, c in enumerate(v)])
    return float(-np.mean(np.log(np.clip(picked, 1e-12, 1.0))))


def engagement_value(arms: Sequence[str | None], table: Mapping[str, Any]) -> dict[str, Any]:
    """What engaging ``arms[i]`` (None: nothing) at each of ``table``'s states realises: the mean value per
    state with Newcombe's paired interval (success with the rule vs bare), rescues, harms, triggers, false
    triggers (at y = 0 states) and triggers per actuator."""
    from vlashield.stats import PairedOutcomes

    bare = np.asarray(table["bare_success"], dtype=bool)
    value = np.array([table["value"][a][i] if a is not None else 0 for i, a in enumerate(arms)])
    fired = np.array([a is not None for a in arms])
    negatives = ~np.asarray(table["y"], dtype=bool)
    paired = PairedOutcomes.of(zip(bare, bare.astype(int) + value == 1))  # success with the rule
    return {
        "states": paired.n,
        "mean_value": float(value.mean()),
        "value_ci95": paired.delta_ci95(),
        "rescues": paired.rescues,
        "harms": paired.harms,
        "triggers": int(fired.sum()),
        "false_triggers": int((fired & negatives).sum()),
        "negatives": int(negatives.sum()),
        "arms": dict(Counter(a for a in arms if a is not None)),
    }


def realised(gate: ValueGate, table: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`engagement_value` of ``gate``'s decisions at ``table``'s states, as the shield takes them."""
    return engagement_value(gate.decisions(table["features"], table["tasks"])[0], table)


def fit_from_branches(
    fit_rows: Sequence[Mapping[str, Any]], val_rows: Sequence[Mapping[str, Any]], config: ValueGateConfig
) -> tuple[ValueGate, dict[str, Any]]:
    """A value gate fit on one set of branches, C and threshold chosen on another (``read_branches``
    rows of disjoint episodes); returns the gate and its validation figures."""
    fit = branch_table(fit_rows, config.actuators)
    val = branch_table(val_rows, config.actuators)
    if set(fit["episodes"]) & set(val["episodes"]):
        raise ValueError("the fitting and validation branches share episodes; branch disjoint splits")
    gate = ValueGate(config).fit(fit, val)
    gate.choose_threshold(val)
    return gate, {"fit_states": len(fit["episodes"]), "threshold": gate.threshold, "val": realised(gate, val)}
