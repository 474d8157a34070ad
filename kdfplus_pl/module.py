"""ContinualLPRModule: the one LightningModule every method trains with.

It holds the student backbone and the method's parts. Each training step
computes the place-recognition loss (batch-hard triplet) on the current-domain
samples, asks every part for its extra terms, and logs each term. Logging goes
straight to the protocol's logger objects with a *protocol-level* step
(``step_offset`` + this domain's step), because a new Trainer per domain
restarts ``global_step`` and the curves of domain 2 must follow domain 1's.
"""

from __future__ import annotations

from typing import Any, Sequence

import lightning as L
import torch
from torch import nn

from kdfplus_pl.data.augment import augment_batch
from kdfplus_pl.data.datamodule import geometric_masks
from kdfplus_pl.losses import BatchHardTripletLoss
from kdfplus_pl.methods.base import MethodPart


class ContinualLPRModule(L.LightningModule):
    def __init__(
        self,
        backbone: nn.Module,
        *,
        margin: float = 0.2,
        lr: float = 1e-4,
        weight_decay: float = 1e-3,
        lr_milestones: Sequence[int] = (30,),
        lr_gamma: float = 0.1,
        augment: bool = True,
        seed: int = 0,
        parts: Sequence[MethodPart] = (),
        log_every_n_steps: int = 10,
    ):
        super().__init__()
        self.backbone = backbone
        self.criterion = BatchHardTripletLoss(margin=margin)
        self.lr = float(lr)
        self.weight_decay = float(weight_decay)
        self.lr_milestones = list(lr_milestones)
        self.lr_gamma = float(lr_gamma)
        self.augment = bool(augment)
        self.seed = int(seed)
        self.parts = list(parts)
        self.log_every_n_steps = int(log_every_n_steps)
        # Set by the protocol before each domain.
        self.domain_id = 0
        self.step_offset = 0
        self.protocol_loggers: list = []

    # ------------------------------------------------------------------ model
    def forward(self, clouds: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.backbone(clouds)

    @torch.no_grad()
    def embed(self, loader, progress: bool = False, desc: str = "embedding") -> torch.Tensor:
        """Descriptors of an eval loader's samples, ordered by sample index (eval mode, no augmentation).

        Gathered with a torchmetrics state, so under DDP every rank ends with all rows.
        """
        from tqdm.auto import tqdm

        from kdfplus_pl.metrics import EmbeddingCollector

        was_training = self.training
        self.eval()
        collector = EmbeddingCollector().to(self.device)
        for batch in tqdm(loader, desc=desc, leave=False, disable=not progress):
            emb = self.backbone(batch["clouds"].to(self.device))["embedding"].float()
            collector.update(emb, batch["index"].to(self.device))
        self.train(was_training)
        return collector.compute()[0].cpu()

    # --------------------------------------------------------------- training
    def _augment(self, clouds: torch.Tensor) -> torch.Tensor:
        if not self.augment:
            return clouds
        gen = torch.Generator(device=clouds.device)
        # Seeded by (seed, domain, step): a resumed run draws the same augmentations.
        gen.manual_seed((self.seed * 1_000_003 + self.domain_id * 10_007 + int(self.global_step)) % (2**63))
        return augment_batch(clouds, gen)

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> dict[str, Any]:
        clouds = self._augment(batch["clouds"])
        out = self.backbone(clouds)
        pos_mask, neg_mask = geometric_masks(batch)
        current = ~batch["is_memory"]
        # L_PR on current-domain samples only (the paper's rule; memory samples serve KD/rehearsal).
        cur_idx = torch.nonzero(current, as_tuple=False).squeeze(1)
        sub_pos = pos_mask[cur_idx][:, cur_idx]
        sub_neg = neg_mask[cur_idx][:, cur_idx]
        pr = self.criterion(out["embedding"][cur_idx], sub_pos, sub_neg)
        out["triplet"] = pr
        out["current_index"] = cur_idx
        out["pos_mask"], out["neg_mask"] = pos_mask, neg_mask
        terms: dict[str, torch.Tensor] = {"pr": pr.loss}
        for part in self.parts:
            terms.update(part.loss(self, batch, out))
        total = torch.stack(list(terms.values())).sum()
        stats = {
            "loss/total": total.detach(),
            **{f"loss/{k}": v.detach() for k, v in terms.items()},
            "triplets/active_fraction": torch.tensor(pr.nonzero_fraction),
            "batch_size": torch.tensor(float(len(batch["clouds"]))),
            "embedding_norm": out["embedding"].detach().norm(dim=1).mean(),
        }
        self.log("loss", total.detach(), prog_bar=True, logger=False, batch_size=len(clouds))
        self.log("active", pr.nonzero_fraction, prog_bar=True, logger=False, batch_size=len(clouds))
        if self.protocol_loggers and self.global_step % self.log_every_n_steps == 0 and not self.trainer.fast_dev_run:
            self.log_protocol({k: float(v) for k, v in stats.items()} | {"lr": self.optimizers().param_groups[0]["lr"]})
        return {"loss": total, "num_triplets": pr.num_triplets, "num_nonzero": pr.num_nonzero}

    def log_protocol(self, metrics: dict[str, float], step: int | None = None) -> None:
        """Log to the protocol's loggers at the protocol-level step."""
        step = self.step_offset + int(self.global_step) if step is None else step
        metrics = {"domain": float(self.domain_id), **metrics}
        for logger in self.protocol_loggers:
            logger.log_metrics(metrics, step=step)

    def configure_optimizers(self):
        # A fresh optimizer and schedule per domain (a new Trainer per domain calls this again).
        params = [p for p in self.parameters() if p.requires_grad]
        opt = torch.optim.Adam(params, lr=self.lr, weight_decay=self.weight_decay)
        sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=self.lr_milestones, gamma=self.lr_gamma)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}

    # -------------------------------------------------------------- checkpoint
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["kdfplus"] = {
            "domain_id": self.domain_id,
            "step_offset": self.step_offset,
            "parts": [p.state_dict() for p in self.parts],
        }

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        state = checkpoint.get("kdfplus", {})
        self.domain_id = state.get("domain_id", self.domain_id)
        self.step_offset = state.get("step_offset", self.step_offset)
        for part, s in zip(self.parts, state.get("parts", [])):
            part.load_state_dict(s)
