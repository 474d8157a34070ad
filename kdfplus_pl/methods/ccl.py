"""CCL's distribution-based distillation (Cui et al., RA-L 2023; cloudcjf/CCL ``losses/inc_loss.py``, class ``KD``).

On the memory samples of the batch, a projection head maps the descriptor to z (Linear(D→D, no bias) →
BN → ReLU → Linear(D→128), L2-normalised). With S = Z Zᵀ for the student and S_old for the frozen
teacher (the previous model's descriptor through the projector as it was at the domain start):
q = softmax_row(S_old ⊙ M / T), log p = log_softmax_row(S ⊙ M / T), M = 1 − I *multiplied* (as CCL's
code: self-similarity becomes logit 0 and still takes part in the softmax), T = 0.1, and
L = λ_e · KL(q ‖ p) (batchmean), λ_e = λ · InCloud's sigmoid relaxation (γ = 10).

The projector belongs to the part (``build_modules``): the module registers it, so it is optimised,
checkpointed and moved with the model. By default L_PR stays the batch-hard triplet, so the projector learns
only through L_KD; ``contrastive.enabled=true`` adds CCL's MoCo objective on the projector
(:mod:`kdfplus_pl.methods.moco`), which by default also takes the triplet's place in the total, as in CCL.

``teacher_bn``: how the teacher's projector normalises. ``running`` (the default: the teacher is in eval mode
throughout) uses the snapshot's running statistics; ``batch`` uses the memory batch's own statistics, as the
student's projector does in training, so that the KL is zero at equal weights (CCL's old model, InCloud-derived,
runs in train mode).
"""

from __future__ import annotations

import copy
from typing import TypeVar

import torch
import torch.nn.functional as F
from torch import nn

from kdfplus_pl.errors import ConfigError
from kdfplus_pl.methods.base import MethodPart, register_part
from kdfplus_pl.methods.moco import ContrastiveBank
from kdfplus_pl.methods.structure import RelaxedWeight


class Projector(nn.Module):
    """CCL's / MICL's projection head; returns L2-normalised rows."""

    def __init__(self, in_dim: int = 256, out_dim: int = 128):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, in_dim, bias=False),
            nn.BatchNorm1d(in_dim),
            nn.ReLU(inplace=True),
            nn.Linear(in_dim, out_dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.net(x), dim=1)


M = TypeVar("M", bound=nn.Module)


def frozen_copy(module: M) -> M:
    """A frozen eval-mode snapshot (the teacher's projector). Its BatchNorm momentum is 0, so running it in
    train mode (``teacher_bn=batch``) normalises by the batch without ever moving the saved statistics."""
    snap = copy.deepcopy(module)
    for p in snap.parameters():
        p.requires_grad_(False)
    for m in snap.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.momentum = 0.0
    return snap.eval()


def distribution_kd(z: torch.Tensor, z_old: torch.Tensor, temperature: float = 0.1) -> torch.Tensor:
    """KL(softmax(S_old ⊙ M / T) ‖ softmax(S ⊙ M / T)) row-wise, batchmean; M = 1 − I multiplied."""
    mask = 1.0 - torch.eye(len(z), dtype=z.dtype, device=z.device)
    log_p = F.log_softmax(z @ z.T * mask / temperature, dim=1)
    with torch.no_grad():
        q = F.softmax(z_old @ z_old.T * mask / temperature, dim=1)
    return F.kl_div(log_p, q, reduction="batchmean")


class ProjectorPart(MethodPart):
    """A part owning a trainable projector and, from domain 1 on, its frozen domain-start snapshot."""

    def __init__(self, proj_dim: int = 128, teacher_bn: str = "running"):
        if proj_dim < 1:
            raise ConfigError(f"method.distill.proj_dim={proj_dim} must be >= 1 (CCL / MICL: 128).")
        if teacher_bn not in ("running", "batch"):
            raise ConfigError(
                f"method.distill.teacher_bn={teacher_bn!r}: choose 'batch' (the memory batch's own "
                "statistics, as the student) or 'running' (the snapshot's, eval mode)."
            )
        self.proj_dim = int(proj_dim)
        self.teacher_bn = teacher_bn
        self.projector: Projector | None = None
        self.teacher_projector: Projector | None = None  # not registered: re-snapshotted at every domain start

    def build_modules(self, embedding_dim: int) -> list[nn.Module]:
        """Called once by the module: what it must register (trained, saved, moved with the model)."""
        if self.projector is None:
            self.projector = Projector(int(embedding_dim), self.proj_dim)
        return [self.projector]

    def on_domain_start(self, module, domain_id: int) -> None:
        # Like the backbone's teacher: the previous step's projector, frozen, taken before this domain trains.
        if domain_id > 0 and self.projector is not None:
            self.teacher_projector = frozen_copy(self.projector)

    def teacher_project(self, emb: torch.Tensor) -> torch.Tensor:
        # The module's train() does not reach the snapshot: its mode is set here, every call.
        assert self.teacher_projector is not None, "on_domain_start snapshots it at every domain after the first"
        tp = self.teacher_projector.to(emb.device).train(self.teacher_bn == "batch" and len(emb) >= 2)
        with torch.no_grad():
            return tp(emb)


@register_part("distribution")
class DistributionDistillation(RelaxedWeight, ProjectorPart):
    needs_teacher = True
    needs_memory = True

    def __init__(
        self,
        weight: float = 1.0,
        temperature: float = 0.1,
        adjust_weight: bool = True,
        gamma: float = 10.0,
        epochs: int | None = None,
        proj_dim: int = 128,
        teacher_bn: str = "running",
        contrastive: dict | None = None,
    ):
        super().__init__(proj_dim, teacher_bn)
        con = dict(contrastive or {})
        try:
            self.contrastive = ContrastiveBank(**con) if con.pop("enabled", False) else None
        except TypeError as err:  # a misspelt key
            raise ConfigError(
                f"method.distill.contrastive: {err}. Keys: enabled, weight, temperature, "
                "num_negatives, momentum, replace_pr."
            ) from None
        # CCL's L_con replaces the triplet in the total (the module still computes and logs it).
        self.replaces_pr = self.contrastive is not None and self.contrastive.replace_pr
        if weight < 0:
            raise ConfigError(f"method.distill.weight={weight} must be >= 0 (CCL: 1).")
        if temperature <= 0:
            raise ConfigError(f"method.distill.temperature={temperature} must be > 0 (CCL: 0.1).")
        if epochs is not None and epochs < 1:
            raise ConfigError(f"method.distill.epochs={epochs} must be >= 1 or null (= trainer.max_epochs).")
        self.weight, self.temperature, self.gamma = float(weight), float(temperature), float(gamma)
        self.adjust_weight = bool(adjust_weight)
        self.epochs = None if epochs is None else int(epochs)

    def on_domain_start(self, module, domain_id: int) -> None:
        super().on_domain_start(module, domain_id)
        if self.contrastive is not None:
            assert self.projector is not None, "build_modules makes the projector before any domain starts"
            self.contrastive.on_domain_start(module, self.projector)

    def state_dict(self) -> dict:
        return {"contrastive": self.contrastive.state_dict()} if self.contrastive is not None else {}

    def load_state_dict(self, state: dict) -> None:
        if self.contrastive is not None:
            self.contrastive.load_state_dict(state.get("contrastive", {}))

    def loss(self, module, batch, out):
        terms = {}
        if self.contrastive is not None:
            con = self.contrastive.loss(module, self.projector, batch, out, out["clouds"])
            if con is not None:
                terms["contrastive"] = con
        return terms | self.distribution_loss(module, out)

    def distribution_loss(self, module, out):
        mem = out["memory_index"]
        old = out.get("teacher_memory")
        # BatchNorm in train mode needs 2 rows; a softmax over one row is trivially 0 anyway.
        if mem.numel() < 2 or old is None or self.teacher_projector is None:
            if len(out["embedding"]) >= 2 and self.projector.training and self.contrastive is None:
                # No L_KD yet (domain 0), and without CCL's contrastive loss nothing else runs the projector: track
                # its BatchNorm statistics anyway, else the eval-mode snapshot normalises with the initial (0, 1).
                with torch.no_grad():
                    self.projector(out["embedding"].detach())
            return {}
        z = self.projector(out["embedding"][mem])
        kd = distribution_kd(z, self.teacher_project(old), self.temperature)
        return {"distribution": self.current_weight(module) * kd}
