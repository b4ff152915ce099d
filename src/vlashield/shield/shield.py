"""``Shield(policy, head, config, correction)``: the frozen policy behind the monitor, gate and actuators,
itself a policy (``reset(seed)``, ``select_action(obs)``).

One control step t of :meth:`Shield.select_action`:

0. (value gate only) decide before acting: at p_{t-1} >= its floor, the learned gate reads the state's
   features and engages the actuator with the highest predicted gain, or none;
1. act: recovery mode inactive -> the policy's own action (its sites read); active -> the actuators
   (:mod:`vlashield.shield.actuators`) produce it;
2. read: the record of the chunk behind that action goes to the :class:`RiskMonitor` -> p_t, z_t, TTF;
3. decide: the :class:`ShieldGate` (a value gate's :class:`ForcedGate`: its engagement's countdown)
   updates with p_t and sets the mode for step t+1; when a remedy
   (residual, replan, resample) enters or exits, the policy's queue is flushed, so the change acts on the
   very next step; retry, halt and handover take over from the next step.

A shield that never triggers calls the policy exactly as the bare loop does (reads do not change
activations) and the policy's chunk noise is keyed on (episode seed, step), so its trajectory is the
base run's, step for step, until the shield first acts (tested).

**Fail-safe.** An exception or a NaN anywhere in the shield, or its own compute (monitor, gate,
correction, candidate scoring: not the policy's chunk computation, nor the view rectifier's calibration
at an episode's first step) over ``time_budget_ms``, makes that
step's action the unshielded one (the policy's state is put back first) and logs a fault in
``shield.faults``; the rest of the episode runs unshielded (fail-open, the default) or, with
``fail_closed``, halts. The control loop never sees the exception.

**Routing** (``config.routed``, with a :class:`~vlashield.shield.routing.DomainRouter` and one correction
per failure domain): at each entry that engages the residual, the router reads the latest chunk's
record and names the active domain (action-expert or vision-upstream); that domain's correction, at its
own site (an expert layer or the vision encoder's output), is the one written until the next entry
(traced as ``domain``).

**View rectification** (``config.view``, with a :class:`~vlashield.rectification.view.ViewRectifier`): at
the first step of an episode the watched cameras' images are compared with their references; a camera
whose light, noise, blur or turn a model explains (traced as ``view.found``: the light's gain / offset /
gamma, the noise level, the blur's point-spread function, the turn in degrees) is restored in every image
the policy and the monitor see for the rest of the episode, and those steps are traced ``rectified``; what
was considered and left out is traced as ``view.abstained`` with the reason. A shield whose rectifier
keeps no correction passes the observation through untouched.

Every step is traced in ``shield.trace`` as a :class:`~vlashield.shield.trace.StepRecord`: p_t, TTF, the
:class:`~vlashield.shield.trace.Mode` the action was taken in (with the remedy's actuators), the gate's
events (:class:`~vlashield.shield.gate.GateEvent`: kind and reason), ||Delta||, the candidates' risks and
the chosen one, chunk computations spent (``policy_calls``; N candidates count N) and the wall time in ms.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from vlashield.correction.online import ResidualCorrection
from vlashield.envs.perturbations import ACTION_EXPERT
from vlashield.policies.base import SitePolicy
from vlashield.rectification.view import ViewEpisode, ViewRectifier
from vlashield.risk.model import RiskHead
from vlashield.risk.monitor import RiskMonitor
from vlashield.shield.actuators import GRASP_FAILURES, ActuatorConfig, RetryMotion
from vlashield.shield.features import state_features
from vlashield.shield.gate import ForcedGate, ShieldGate, ShieldGateConfig
from vlashield.shield.routing import DOMAINS, DomainRouter
from vlashield.shield.trace import Mode, StepRecord
from vlashield.shield.value_gate import VALUE_GATE_ARMS, ValueGate

__all__ = ["Shield", "ShieldConfig"]

Record = dict[str, np.ndarray]  # site -> (D,) pooled activations of the latest chunk


@dataclass
class ShieldConfig:
    gate: ShieldGateConfig = field(default_factory=ShieldGateConfig)
    actuators: ActuatorConfig = field(default_factory=ActuatorConfig)
    fail_closed: bool = False  # on a fault: halt (True) or run unshielded (False)
    time_budget_ms: float = 0.0  # the shield's own compute per step; 0: no limit
    activation_dtype: str = "float16"  # as the risk head's training data stored activations
    # a learned ValueGate decides instead of `gate`: it engages ONE of `actuators.actuators` at a time
    value_gate: bool = False
    # a DomainRouter picks, at each residual entry, the failure domain's correction (and so its site)
    routed: bool = False
    # a ViewRectifier deblurs / turns back cameras found blurred / turned at the episode's first step
    view: bool = False

    def validate(self) -> None:
        self.gate.validate()
        if self.routed and not self.actuators.uses("residual"):
            raise ValueError("a routed shield routes the residual: its actuators must include it")
        self.actuators.validate(choice=self.value_gate)
        if self.value_gate and not set(self.actuators.actuators) <= set(VALUE_GATE_ARMS):
            raise ValueError(
                f"a value gate chooses among {list(VALUE_GATE_ARMS)}, got {self.actuators.actuators}"
            )
        if self.gate.always_on and set(self.actuators.actuators) & {"retry", "halt", "handover"}:
            raise ValueError("an always-on gate only combines with residual, replan and resample")
        if self.time_budget_ms < 0:
            raise ValueError(f"time_budget_ms must be >= 0, got {self.time_budget_ms}")


def _routes(
    router: DomainRouter | None, corrections: dict[str, ResidualCorrection] | None
) -> dict[str, ResidualCorrection]:
    """The routed shield's domain -> correction, checked against the router's routes."""
    if router is None or not corrections or set(corrections) != set(DOMAINS):
        raise ValueError(f"a routed shield needs a DomainRouter and a correction for each of {list(DOMAINS)}")
    for domain, correction in corrections.items():
        if correction.site != router.config.routes[domain]:
            raise ValueError(
                f"the router sends {domain} to {router.config.routes[domain]}, but its correction is at "
                f"{correction.site}"
            )
    return corrections


class Shield:
    """``gate``: the decision maker, ``ShieldGate(config.gate)`` by default; a :class:`ForcedGate` for
    counterfactual branches, which engage the actuators at a chosen step (:meth:`engage`).

    ``value_gate`` (with ``config.value_gate``): before each step taken in bare mode at risk >= its floor,
    the shield reads the state's features (:mod:`vlashield.shield.features`; N + 1 chunk computations,
    counted in the trace) and the learned gate picks the actuator to engage for its budget, or none
    (:mod:`vlashield.shield.value_gate`).

    ``router`` and ``corrections`` (domain -> correction, each at the site the router's ``routes`` name
    for it; with ``config.routed``): see the module doc; ``correction`` is then the action-expert one."""

    def __init__(
        self,
        policy: SitePolicy,
        head: RiskHead,
        config: ShieldConfig,
        correction: ResidualCorrection | None = None,
        gate: ShieldGate | ForcedGate | None = None,
        value_gate: ValueGate | None = None,
        router: DomainRouter | None = None,
        corrections: dict[str, ResidualCorrection] | None = None,
        view: ViewRectifier | None = None,
    ):
        config.validate()
        if config.view != (view is not None):
            raise ValueError("config.view and a ViewRectifier go together: pass both or neither")
        if config.value_gate != (value_gate is not None):
            raise ValueError("config.value_gate and a ValueGate go together: pass both or neither")
        if value_gate is not None and set(value_gate.config.actuators) != set(config.actuators.actuators):
            raise ValueError(
                f"the value gate chooses among {value_gate.config.actuators}, the shield's actuators are "
                f"{config.actuators.actuators}"
            )
        if config.routed != (router is not None):
            raise ValueError("config.routed and a DomainRouter go together: pass both or neither")
        routes = _routes(router, corrections) if config.routed else None
        if routes is not None:
            correction = routes[ACTION_EXPERT]
        if config.actuators.uses("residual") and correction is None:
            raise ValueError("the residual actuator needs a ResidualCorrection (a trained flow)")
        missing = [s for s in [*head.site_names, *(router.sites if router else [])] if s not in policy.sites]
        if missing:
            raise ValueError(f"the risk head or router reads sites {missing} that this policy does not have")
        self.policy, self.head, self.config, self.router = policy, head, config, router
        self.corrections: dict[str, ResidualCorrection | None] = (
            dict(routes) if routes is not None else {ACTION_EXPERT: correction}
        )
        extra = [c.site for c in self.corrections.values() if c is not None] + (
            router.sites if router else []
        )
        self.monitor = RiskMonitor(head, extra, config.activation_dtype, policy.n_action_steps)
        self.value_gate, self.view = value_gate, view
        if gate is None:
            gate = ForcedGate() if value_gate is not None else ShieldGate(config.gate)
        self.gate = gate
        self._experts: dict[str, Any] = {}
        before = set(vars(self))
        self.reset()
        # the per-episode fields (what reset() sets) besides the policy, monitor, gate: get_state carries them
        self._episode_fields = tuple(name for name in vars(self) if name not in before)

    # ------------------------------------------------------------------------------------ policy API
    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)
        self.monitor.reset()
        self.gate.reset()
        self.seed = 0 if seed is None else int(seed)
        self.trace: list[StepRecord] = []
        self.faults: list[dict[str, Any]] = []
        # an always-on gate is active from the first step, with no entry
        self.mode = Mode.RECOVERY if self.gate.active and self.config.actuators.remedies() else Mode.BARE
        self._handover: Any | None = None  # the fallback controller driving (Mode.HANDOVER)
        self._retry: RetryMotion | None = None  # the back-off motion (Mode.RETRY)
        self._retries = 0
        self._record: Record | None = None
        self._states: list[np.ndarray] = []
        self.risks: list[float] = []  # calibrated p_t of every step so far
        self._last_action: np.ndarray | None = None
        self._engaged = self.config.actuators  # the actuators of the current (or next) engagement
        self._domain = ACTION_EXPERT  # whose correction the residual writes (routing changes it)
        self._view_episode = ViewEpisode()  # what the view rectifier found this episode

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        started = time.perf_counter()
        entry = StepRecord(len(self.trace))
        self._entry, self._policy_s = entry, 0.0
        if self.mode is Mode.FAULTED:
            action = self._fallback(obs, entry)
        else:
            saved = self.policy.get_state()
            try:
                action = self._shielded(self._rectified(obs, entry), entry)
                own_ms = 1000 * (time.perf_counter() - started - self._policy_s) - entry.view.ms
                if self.config.time_budget_ms and own_ms > self.config.time_budget_ms:
                    raise TimeoutError(f"shield step took {own_ms:.1f} ms > {self.config.time_budget_ms} ms")
                if not np.all(np.isfinite(action)):
                    raise FloatingPointError("shield produced a non-finite action")
            except Exception as err:  # the fail-safe: never let the shield crash the control loop
                self.faults.append({"t": entry.t, "kind": type(err).__name__, "message": str(err)})
                entry.fault = type(err).__name__
                self.mode = Mode.HALTED if self.config.fail_closed else Mode.FAULTED
                self.policy.set_state(saved)
                action = self._fallback(obs, entry)
        entry.ms = 1000 * (time.perf_counter() - started)
        entry.policy_ms = 1000 * self._policy_s
        self.trace.append(entry)
        self._last_action = np.asarray(action, dtype=np.float64)
        return self._last_action

    @property
    def halted(self) -> bool:
        """A safe stop: the episode ends here (not a success)."""
        return self.mode is Mode.HALTED

    @property
    def sites(self) -> list[str]:
        return self.monitor.sites

    @property
    def correction(self) -> ResidualCorrection | None:
        """The correction the residual writes now (the routed domain's; the only one unrouted)."""
        return self.corrections[self._domain]

    def _residual(self) -> ResidualCorrection:
        """:attr:`correction`, which a shield whose actuators write the residual always has."""
        correction = self.correction
        if correction is None:
            raise ValueError("the residual needs a ResidualCorrection; this shield has none")
        return correction

    def get_state(self) -> dict[str, Any]:
        """The whole episode state (policy, monitor, gate, traces), for branches restored later."""
        return copy.deepcopy(
            {
                "policy": self.policy.get_state(),
                "monitor": self.monitor.get_state(),
                "gate": self.gate.__dict__,
                "episode": {name: getattr(self, name) for name in self._episode_fields},
            }
        )

    def set_state(self, state: dict[str, Any]) -> None:
        state = copy.deepcopy(state)  # a state is restored many times
        self.policy.set_state(state["policy"])
        self.monitor.set_state(state["monitor"])
        self.gate.__dict__.update(state["gate"])
        for name, value in state["episode"].items():
            setattr(self, name, value)

    def engage(self, obs: dict[str, Any], steps: int | None) -> None:
        """Enter recovery mode now, before the step at ``obs``, as a gate entry would have at the end of
        the step before; a remedy stays on for ``steps`` steps (None: to the end). Needs a
        :class:`ForcedGate`, and a reading (at least one step taken)."""
        if not isinstance(self.gate, ForcedGate):
            raise TypeError("engage needs a shield built with gate=ForcedGate()")
        if self.monitor.reading is None:
            raise RuntimeError("engage needs at least one step taken since reset (no risk reading yet)")
        # this shield's own actuators (a restored state may hold another engagement's)
        self._enter(obs, self.trace[-1], self.config.actuators, steps, "forced")

    # ----------------------------------------------------------------------------------- one step
    def _rectified(self, obs: dict[str, Any], entry: StepRecord) -> dict[str, Any]:
        """``obs`` with the cameras the view rectifier found blurred or turned fixed (at the first step; a
        blur that begins later at the chunk step it is found, with ``onset_ratio``). A halted or handed-over
        episode never calls the policy again: its images are left as they are."""
        if self.view is None or self.mode in (Mode.HALTED, Mode.HANDOVER):
            return obs
        # calibrated once per episode, outside the per-step budget (like the policy's calls)
        seen, entry.view = self.view.observe(obs, self._view_episode, not self.policy.queued)
        return seen

    def _shielded(self, obs: dict[str, Any], entry: StepRecord) -> np.ndarray:
        if self.mode is Mode.HALTED:
            entry.mode = Mode.HALTED
            return self._hold()
        if self.mode is Mode.HANDOVER:
            entry.mode = Mode.HANDOVER
            assert self._handover is not None  # set with the mode
            return self._handover.select_action(obs)
        if self.value_gate is not None and self.mode is Mode.BARE:
            self._value_decision(obs, entry)
        if self.mode is Mode.RETRY:
            assert self._retry is not None  # set with the mode
            action = self._retry.action(obs)
            if action is not None:
                entry.mode = Mode.RETRY
                return action
            self._on_exit()
            self.policy.flush()  # the policy tries again from here, with a new chunk
            entry.mode = Mode.RETRY  # the shield changed this step: the retry ended on it
            entry.note(self.gate.release("retry_done"))
        remedy = self.mode is Mode.RECOVERY
        action, record, fresh = self._remedy(obs, entry) if remedy else self._bare(obs, entry)
        assert record is not None  # the episode's first step computes a chunk
        reading = self.monitor.push(record, fresh)
        entry.p, entry.ttf = reading.p, reading.ttf
        self._states.append(np.asarray(obs["state"], dtype=np.float64))
        self.risks.append(reading.p)
        change = float("inf")
        if self._last_action is not None and entry.mode is Mode.BARE:
            change = float(np.linalg.norm(action - self._last_action))
        event = self.gate.step(reading.p, obs.get("task"), change, lambda: self._candidate_change(obs))
        entry.note(event)
        if event.kind == "enter":
            self._on_enter(obs, reading)
        elif event.kind == "exit" and remedy:
            self._on_exit()
            self.policy.flush()  # the bare policy resumes at once
        return action

    def _value_decision(self, obs: dict[str, Any], entry: StepRecord) -> None:
        """The learned gate, before the step at ``obs`` is taken: engage the actuator with the highest
        predicted gain if it clears the threshold (the branches' engagement point, exactly)."""
        reading, gate = self.monitor.reading, self.value_gate
        assert gate is not None  # asked only of a value-gated shield
        if reading is None or reading.p < gate.config.min_p or not gate.can_engage:
            return  # (a gate that cannot engage anywhere is not asked, and its features are not computed)
        n = self.config.actuators.num_samples
        features = self._timed_policy(state_features, self, obs, n)
        entry.policy_calls += n + int(self.correction is not None)
        arm, gain = gate.decide(features, obs["task"])
        entry.value_gain = round(gain, 4)
        if arm is None:
            return
        actuators = dataclasses.replace(self.config.actuators, actuators=(arm,))
        self._enter(obs, entry, actuators, gate.config.budget, f"value:{arm}")

    def _enter(
        self,
        obs: dict[str, Any],
        entry: StepRecord,
        actuators: ActuatorConfig,
        steps: int | None,
        why: str,
    ) -> None:
        """An entry the ForcedGate is told of (a branch's or the value gate's), traced in ``entry``."""
        self._entry, self._engaged = entry, actuators
        assert isinstance(self.gate, ForcedGate)  # engage() and the value gate both bring one
        entry.note(self.gate.engage(steps, why))
        self._on_enter(obs, self.monitor.reading)

    def _on_enter(self, obs: dict[str, Any], reading) -> None:
        cfg = self._engaged
        if self.router is not None and cfg.uses("residual") and self._record is not None:
            self._domain = self.router.route({s: self._record[s] for s in self.router.sites})[0]
            self._entry.domain = self._domain
        if cfg.remedies():
            self.mode = Mode.RECOVERY
            self.policy.flush()  # the remedy acts on the very next step
        elif cfg.uses("halt"):
            self.mode = Mode.HALTED
        elif cfg.uses("handover"):
            from vlashield.policies.scripted import scripted_expert

            task = obs["task"]
            self.mode = Mode.HANDOVER
            self._handover = self._experts.setdefault(task, scripted_expert(task))
            self._handover.reset()  # a stateful expert (LIBERO) plans from the state it takes over
        elif cfg.uses("retry"):
            if self._retries >= cfg.retry_budget:
                self._entry.note(self.gate.release("retry_budget"))
                return
            self._retries += 1
            posterior = self.correction.type_posterior(reading.z) if self.correction is not None else {}
            grasp = bool(posterior) and max(posterior, key=lambda kind: posterior[kind]) in GRASP_FAILURES
            actions = self.policy.action_space
            self.mode = Mode.RETRY
            self._retry = RetryMotion.plan(
                self._states,
                self.risks,
                self.config.gate.delta_low,
                actions.gripper_command(self._last_action),
                grasp,
                cfg,
                actions,
            )

    def _on_exit(self) -> None:
        """A remedy or a retry ended: the bare policy acts again."""
        self.mode, self._retry = Mode.BARE, None

    def _hold(self) -> np.ndarray:
        """Stand still in the policy's action space, the gripper's last command kept."""
        return self.policy.action_space.hold(self._last_action)

    def _fallback(self, obs: dict[str, Any], entry: StepRecord) -> np.ndarray:
        if self.mode is Mode.HALTED:  # a fault, fail-closed
            entry.mode = Mode.HALTED
            return self._hold()
        entry.mode = Mode.FAULTED
        action = self.policy.select_action(obs)
        entry.policy_calls += int(self.policy.new_chunk)
        return action

    def _timed_policy(self, fn, *args, **kwargs):
        started = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self._policy_s += time.perf_counter() - started

    def _latest(self, capture, row: int = 0) -> dict[str, np.ndarray] | None:
        if not capture.records:
            return None
        latest = capture.latest()
        return {s: latest[s][row].numpy() for s in self.sites}

    def _bare(self, obs: dict[str, Any], entry: StepRecord) -> tuple[np.ndarray, Record | None, bool]:
        """The policy's own action, the record behind it and whether that record is a new chunk's (the
        hooks are installed only for a step that computes a chunk)."""
        if self.policy.queued:
            return self._timed_policy(self.policy.select_action, obs), self._record, False
        with self.policy.read(self.sites) as capture:
            action = self._timed_policy(self.policy.select_action, obs)
        entry.policy_calls += int(self.policy.new_chunk)
        fresh = bool(capture.records)
        self._record = self._latest(capture) if fresh else self._record
        return action, self._record, fresh

    def _delta(self, task: str) -> torch.Tensor | None:
        """alpha * U_k f(z_t, c) from the latest reading, or None before the first one."""
        reading = self.monitor.reading
        if reading is None:
            return None
        correction = self._residual()
        key = (self.config.actuators.seed, self.seed, len(self.trace))
        delta = correction.delta(reading.z, self.monitor.history(correction.site), task, key)
        delta = self.config.actuators.alpha * delta
        if not bool(delta.isfinite().all()):
            raise FloatingPointError("the correction is not finite")
        return delta

    def _remedy(self, obs: dict[str, Any], entry: StepRecord) -> tuple[np.ndarray, Record | None, bool]:
        cfg = self._engaged
        entry.mode, entry.actuators = Mode.RECOVERY, tuple(cfg.actuators)
        if cfg.uses("replan"):
            self.policy.flush()
        if self.policy.queued:
            return self._pop(obs, entry)
        delta = self._delta(obs["task"]) if cfg.uses("residual") else None
        n = cfg.num_samples if cfg.uses("resample") else 1
        with ExitStack() as stack:
            if delta is not None:
                stack.enter_context(self.policy.write(self._residual().site, delta))
                entry.delta_norm = float(delta.norm())
            capture = stack.enter_context(self.policy.read(self.sites))
            chunks = self._timed_policy(self.policy.predict_action_chunk, obs, n)
        entry.policy_calls += n
        chosen = 0
        if n > 1:
            latest = capture.latest()
            risks = self.monitor.score({s: latest[s].numpy() for s in self.sites})
            chosen = int(np.argmin(risks))
            entry.candidates, entry.chosen = [round(float(r), 4) for r in risks], chosen
        self._record = self._latest(capture, chosen)
        self.policy.enqueue(chunks[chosen])
        return self.policy.select_action(obs), self._record, True

    def _pop(self, obs: dict[str, Any], entry: StepRecord) -> tuple[np.ndarray, Record | None, bool]:
        """The next queued action of a chunk the remedy computed (its record stays the latest)."""
        return self.policy.select_action(obs), self._record, False

    def _candidate_change(self, obs: dict[str, Any]) -> float:
        """max |corrected chunk - base chunk| at this observation and the same noise (the candidate action
        gate); infinite where the remedy has no residual to test."""
        if not self._engaged.uses("residual"):
            return float("inf")
        base = self._timed_policy(self.policy.predict_action_chunk, obs)[0]
        self._entry.policy_calls += 2
        return self._timed_policy(self.residual_change, obs, base)

    def residual_change(self, obs: dict[str, Any], base: np.ndarray) -> float:
        """max |corrected chunk - ``base``| over the chunk, the corrected one computed at this observation
        and step's noise with the residual written at the correction site (one chunk computation)."""
        delta = self._delta(obs["task"])
        if delta is None:
            raise RuntimeError("the residual needs a risk reading: take a step first")
        with self.policy.write(self._residual().site, delta):
            corrected = self.policy.predict_action_chunk(obs)[0]
        return float(np.abs(corrected - base).max())
