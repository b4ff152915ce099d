"""The run folder of ``vla-shield demo``: its stages in order, the folder each writes, and the shield
arms the closed loop evaluates. The pipeline writes this layout and the report reads it; both import it
from here, so neither depends on the other for a name.

=============  ===============================================================  ==========================
stage          what it does                                                      writes (in DIR)
=============  ===============================================================  ==========================
``check``      renderer, speed, scripted-expert success per family               env_check.json
``collect``    labelled, perturbed episodes with activations; split by layout   dataset/
``phase1``     probes, risk head, calibration, gate sweep, SAFE baselines       phase1/ (summary.md)
``ablation``   the paper's Runs A-D and C with the step input (Table 3)         ablation/table3.json
``phase2``     subspace, conceptors, residual flows, potent split, rescue test;  phase1/corrector/, flows,
               the paper-faithful shield (its settings from val)                 paper/
``branch``     counterfactual branches of train and val episodes (the paper     branches/ (value/shield)
               shield's actuators); a learned value gate fit on them
``view``       view rectifier's nominal references; the paper-faithful shield   view/shield
               with view rectification
``tune``       candidate shields (the value gate and the view-rectifying one     tuning/ (tuning.json)
               among them) paired against the base policy, tuning seeds
``evaluate``   chosen, paper-faithful, value-gated and view-rectifying shield,  closed_loop/<arm>/
               held-out seeds
``report``     summary.json, figures, report.html, paired videos                summary.json, report.html
=============  ===============================================================  ==========================

Every stage records itself in ``DIR/stages/<name>.json`` (:mod:`vlashield.stages`).
"""

from __future__ import annotations

__all__ = [
    "ABLATION",
    "ARMS",
    "BRANCHES",
    "CHECK",
    "CLOSED_LOOP",
    "DATASET",
    "PAPER",
    "PHASE1",
    "STAGES",
    "TUNING",
    "VIEW",
    "VIEW_CANDIDATE",
]

STAGES = ("check", "collect", "phase1", "ablation", "phase2", "branch", "view", "tune", "evaluate", "report")

CHECK = "env_check.json"  # check's record of the benchmark
DATASET = "dataset"  # the collection
PHASE1 = "phase1"  # Phase 1's run folder (Phase 2 writes into it too: corrector/, flows)
ABLATION = "ablation"  # Runs A-D
PAPER = "paper"  # the paper-faithful shield, which the branches and the view rectifier start from
BRANCHES = "branches"  # train/, val/, value/shield (the value-gated shield)
VIEW = "view"  # shield/ (the paper-faithful shield with view rectification)
TUNING = "tuning"  # the chosen shield in shield/, every candidate in candidates/<name>/shield
CLOSED_LOOP = "closed_loop"  # <arm>/closed_loop.json, base_pairs.jsonl (base arms shared by the arms)

VIEW_CANDIDATE = "paper+view"  # the tuning candidate: the paper-faithful shield with view rectification
ARMS = {  # arm -> shield folder evaluated on held-out seeds (value, view: when the demo makes them)
    "chosen": f"{TUNING}/shield",
    "paper": f"{TUNING}/candidates/paper/shield",
    "value": f"{TUNING}/candidates/value/shield",
    "view": f"{TUNING}/candidates/{VIEW_CANDIDATE}/shield",
}
