"""Shielding at the vision encoder. Does the conceptor mass pattern invert at vision sites
(the paper's §6 hypothesis), and does a correction injected at ``vision.out`` rescue image-blur and
viewpoint failures that an expert-site correction cannot?

    python benchmarks/vision_sites.py --data DATA --run RUN --out WORK [--budget 20]

DATA: a split collection that captured vision sites beside the expert ones (``vla-shield collect --config``
with ``sites: [..., vision.layer.1, vision.out]``); RUN: its Phase 1 run (``vla-shield phase1``: risk
head, val-chosen gate, injection site).

1. **Conceptor mass by site and failure family** (training split): at every captured site, each class's
   conceptor quota at equal class sizes (:func:`~vlashield.correction.phase2.layer_quotas`), classes =
   successful episodes' steps and, per perturbation family, the failed episodes' steps heading to
   failure (y = 1, t <= t_f). The paper's hypothesis: vision-upstream families hold *more* mass than
   action-expert ones at vision sites, the reverse of the expert layers.
2. **Oracle-trigger rescue at each site** (test split; :func:`~vlashield.correction.rescue.run_rescue`):
   a corrector, conceptors and flows fitted at the expert injection site and at ``vision.out`` (copies
   of RUN under WORK), then the rescue test on failed image-blur and camera-shift episodes (and random
   steps of successful ones for harms), per role, with Wilson intervals.
3. ``benchmarks/results/vision_sites.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from vlashield.correction.classes import class_masks
from vlashield.correction.configuration_correction import CorrectionConfig
from vlashield.correction.phase2 import layer_quotas, run_fit_subspace, run_train_flow
from vlashield.correction.rescue import RescueConfig, run_rescue
from vlashield.correction.training import FlowConfig
from vlashield.envs.perturbations import FAMILIES
from vlashield.io import code_version, read_metrics, write_json
from vlashield.policies.factory import load_policy
from vlashield.risk.data import load_split
from vlashield.rollout.dataset import RolloutDataset

UPSTREAM = ("image_blur", "camera_shift")


def family_masks(data) -> dict:
    """Success steps, and per family the failed episodes' steps heading to failure."""
    heading = class_masks(data)["failure"]
    family = data.per_step("family")
    masks = {"success": class_masks(data)["success"]}
    masks |= {f"fail.{f}": heading & (family == f) for f in FAMILIES if f != "nominal"}
    return masks


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True)
    parser.add_argument("--run", required=True, help="the Phase 1 run of DATA")
    parser.add_argument("--out", required=True, help="work folder (one run copy per correction site)")
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--budget", type=int, default=20)
    parser.add_argument("--vision-site", default="vision.out")
    parser.add_argument("--result", default="benchmarks/results/vision_sites.json")
    args = parser.parse_args()
    code = code_version()  # the code this run loaded, before anything can change under it
    started, out = time.time(), Path(args.out)
    dataset, policy = RolloutDataset(args.data), load_policy(args.policy)
    train = load_split(dataset, "train")
    masks = family_masks(train)
    quotas = layer_quotas(train, masks)
    quotas["steps_available"] = {n: int(m.sum()) for n, m in masks.items()}
    expert_site = read_metrics(Path(args.run), "injection_site", "vla-shield probe")["site"]
    rescue = {}
    for site in (expert_site, args.vision_site):
        run = out / site
        if not (run / "metrics.json").exists():
            shutil.copytree(args.run, run, dirs_exist_ok=True)
        run_fit_subspace(dataset, run, CorrectionConfig(site=site))
        run_train_flow(dataset, run, FlowConfig())
        m = run_rescue(
            dataset,
            run,
            policy,
            RescueConfig(budget=args.budget, families=UPSTREAM),
            progress=lambda d, t, s=site: print(
                f"rescue at {s}: {d}/{t} ({time.time() - started:.0f} s)", flush=True
            ),
        )
        rescue[site] = m["rescue"]
    probes = read_metrics(Path(args.run), "probes", "vla-shield probe")
    result = {
        "data": dataset.provenance() | {"sites": list(dataset.sites)},
        "probe_val_auc": {site: probes[site]["val"]["all"] for site in dataset.sites if site in probes},
        "conceptor_quota_by_family": quotas,
        "rescue": rescue,
        "seconds": round(time.time() - started),
    }
    print(
        json.dumps(
            {
                s: {k: v for k, v in r.items() if k in ("conceptor", "gaussian", "expert")}
                for s, r in rescue.items()
            },
            indent=1,
        )
    )
    result["code"] = code
    write_json(args.result, result)


if __name__ == "__main__":
    main()
