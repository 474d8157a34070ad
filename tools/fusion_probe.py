"""How much does knowledge fusion cost or save at one domain boundary of a finished (or running) run?

    python tools/fusion_probe.py RUN_DIR --step 1 [--alphas 0,0.25,0.5,0.75,1] [--recompute-bn]

At the end of domain ``step`` the domain's Lightning checkpoint (``domains/<step>_<name>/last.ckpt``)
still holds the student before fusion and its teacher. This loads both, fuses them at each α
(θ = α·θ_teacher + (1−α)·θ_student, the rule of ``kdfplus_pl.methods.fusion``: α = 0 is the
student, α = 1 the teacher) and prints Recall@1 on every domain seen so far, one row per α.
``--recompute-bn`` adds, for each α, a row with the BatchNorm statistics re-estimated on the current
domain's training clouds (the usual repair after weight averaging, SWA's ``update_bn``), to tell a
statistics mismatch from a genuine interpolation between the two models.
Written for the fusion diagnosis of docs/results_v2.md (MinkLoc3D); works for any backbone and method
whose run has a teacher.
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from torch.optim.swa_utils import update_bn

from kdfplus_pl.checkpoints import load_checked
from kdfplus_pl.config import domain_configs
from kdfplus_pl.data.prepare import prepare_domain
from kdfplus_pl.errors import ConfigError
from kdfplus_pl.methods.fusion import fuse_into
from kdfplus_pl.protocol import build_module, evaluate_domain


def _prefixed(state: dict, prefix: str) -> dict:
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def probe(
    run_dir: Path, step: int, alphas: list[float], recompute_bn: bool = False, bn_clouds: int = 512
) -> list[dict]:
    """One row per (α, statistics): ``{"alpha", "bn", "recall"}`` with Recall@1 per domain 0..step."""
    cfg = OmegaConf.load(run_dir / "config.yaml")
    found = sorted((run_dir / "domains").glob(f"{step}_*/last.ckpt"))
    if not found:
        raise ConfigError(
            f"{run_dir}/domains/{step}_*/last.ckpt not found: the probe needs the checkpoint "
            "Lightning writes at the end of that domain (run without fast_dev_run, and with "
            "checkpoint.keep_domain_checkpoints=true: by default a finished domain's checkpoint "
            "is deleted once the next step is saved)."
        )
    try:
        state = load_checked(found[0])["state_dict"]  # the sha256 recorded when it was written, weights only
    except ValueError as err:
        raise ConfigError(f"{found[0]} cannot be read: {err}. Rerun that domain to rewrite it.") from err
    teacher_state = _prefixed(state, "teacher.")
    if not teacher_state:
        raise ConfigError(
            f"{found[0]} holds no teacher: step {step} of method={cfg.method.name} had none "
            "(step 0 never has one; fine-tuning, EWC have none)."
        )
    stores = [prepare_domain(d, cfg.data) for d in domain_configs(cfg)[: step + 1]]
    module = build_module(cfg).eval()
    student_state = copy.deepcopy(_prefixed(state, "backbone."))
    teacher = copy.deepcopy(module.backbone)
    teacher.load_state_dict(teacher_state)
    current = stores[step]
    pick = np.random.default_rng(0).permutation(current.train_idx)[:bn_clouds]
    clouds = torch.as_tensor(np.asarray(current.clouds[np.sort(pick)]), dtype=torch.float32)
    rows = []
    for a in alphas:
        for bn in [False, True] if recompute_bn else [False]:
            module.backbone.load_state_dict(student_state)
            fuse_into(module.backbone, teacher, a)
            if bn:  # every BatchNorm's statistics re-estimated as a plain average over the clouds
                update_bn(clouds.split(32), module.backbone)
            module.backbone.eval()
            recall = [float(evaluate_domain(module, s, cfg.eval.batch_size, False)["recall_at_1"]) for s in stores]
            rows.append({"alpha": a, "bn": "recomputed" if bn else "fused", "recall": recall})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--step", type=int, default=1, help="the domain boundary (0-based; needs a teacher: >= 1)")
    ap.add_argument("--alphas", default="0,0.25,0.5,0.75,1")
    ap.add_argument("--recompute-bn", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    alphas = [float(a) for a in args.alphas.split(",")]
    rows = probe(args.run_dir, args.step, alphas, args.recompute_bn)
    cfg = OmegaConf.load(args.run_dir / "config.yaml")
    names = [d["name"] for d in domain_configs(cfg)][: args.step + 1]
    print("| α (teacher share) | BN statistics | " + " | ".join(names) + " | mean |")
    print("|---" * (len(names) + 3) + "|")
    for r in rows:
        print(
            f"| {r['alpha']:g} | {r['bn']} | "
            + " | ".join(f"{x:.1f}" for x in r["recall"])
            + f" | {np.mean(r['recall']):.1f} |"
        )


if __name__ == "__main__":
    main()
