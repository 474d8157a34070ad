"""Knowledge fusion (KDF), **reconstructed**: "integrate the knowledge of old and new models".

After each domain with a teacher, the student's parameters and float buffers (BatchNorm
statistics) become θ ← α·θ_old + (1−α)·θ_new (parameter-space fusion, weight averaging).
α = 0.5 by default. The fused model is what gets evaluated, selects memory and becomes the
next teacher (the protocol's fixed boundary order).
"""

from __future__ import annotations

import torch

from kdfplus_pl.errors import ConfigError
from kdfplus_pl.methods.base import MethodPart, register_part


@torch.no_grad()
def fuse_into(student: torch.nn.Module, teacher: torch.nn.Module, alpha: float) -> None:
    t_state = teacher.state_dict()
    for name, value in student.state_dict().items():
        if value.dtype.is_floating_point:
            value.mul_(1 - alpha).add_(t_state[name].to(value), alpha=alpha)


@register_part("fusion")
class KnowledgeFusion(MethodPart):
    needs_teacher = True

    def __init__(self, alpha: float = 0.5):
        if not 0 <= alpha <= 1:
            raise ConfigError(f"method.fusion.alpha={alpha} must be within [0, 1].")
        self.alpha = float(alpha)

    def on_domain_end(self, module, trainer, domain_id: int) -> None:
        if module.teacher is not None:
            fuse_into(module.backbone, module.teacher, self.alpha)
