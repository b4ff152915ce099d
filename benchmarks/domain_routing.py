"""Can the failure domain (action-expert vs vision-upstream) be read from the sites, and
from which? A :class:`~vlashield.shield.routing.DomainRouter` fit on the training split, C chosen on val,
judged once on test, reading the expert sites, the vision sites, or both.

    python benchmarks/domain_routing.py --data DATA

DATA: a split collection with expert and vision sites (the ``vision`` preset). Steps: (a) every step of
the perturbed episodes (which domain is the perturbation in), (b) the steps heading to failure of the
failed ones (y = 1, t <= t_f: where a router would send a correction). ``benchmarks/results/
domain_routing.json``: accuracy and AUC per site set and step set, with the step counts per domain.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vlashield.io import code_version, write_json
from vlashield.risk.data import load_split
from vlashield.rollout.dataset import RolloutDataset
from vlashield.shield.routing import (
    STEP_SETS,
    DomainRouter,
    RouterConfig,
    routing_quality,
    routing_steps,
    site_sets,
)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True)
    parser.add_argument("--result", default="benchmarks/results/domain_routing.json")
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    dataset = RolloutDataset(args.data)
    splits = {name: load_split(dataset, name) for name in ("train", "val", "test")}
    result = {"data": dataset.provenance() | {"sites": list(dataset.sites)}, "step_sets": {}}
    for which in STEP_SETS:
        train, val, test = (routing_steps(splits[n], which) for n in ("train", "val", "test"))
        entry = {
            "steps_per_domain": {
                n: {"action_expert": int((d == 0).sum()), "vision_upstream": int((d == 1).sum())}
                for n, (_, d) in zip(("train", "val", "test"), (train, val, test))
            }
        }
        for name, sites in site_sets(dataset.sites).items():
            try:
                router = DomainRouter(RouterConfig(sites=sites)).fit(*train, *val)
            except ValueError as err:
                entry[name] = f"not fitted: {err}"
                continue
            entry[name] = routing_quality(router, *test)
        result["step_sets"][which] = entry
    print(json.dumps(result["step_sets"], indent=1))
    result["code"] = code
    write_json(Path(args.result), result)


if __name__ == "__main__":
    main()
