"""The loss-prediction head of KDF+: Linear–BN–ReLU–Linear on the backbone's GeM feature.

It predicts each current-domain sample's own place-recognition (triplet) loss
and learns by MSE against it. The target is detached (the head must not push
the backbone to make losses easy to predict); the input is not, so the head
trains "jointly with the entire model" as the paper says. For PointNetVLAD
the head reads the GeM pooling of the same point features NetVLAD aggregates
(the paper places it after GeM, which MinkLoc3D / CASSPR have and NetVLAD
backbones do not).
"""

from __future__ import annotations

import torch
from torch import nn


class LossHead(nn.Module):
    def __init__(self, in_dim: int, hidden: int = 128):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1)
        )

    def forward(self, gem: torch.Tensor) -> torch.Tensor:
        return self.net(gem).squeeze(-1)


def loss_head_mse(pred: torch.Tensor, per_sample_loss: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """MSE(L_PR, L_Pre) over anchors that had a triplet; the target is detached."""
    if not valid.any():
        return pred.sum() * 0.0
    return nn.functional.mse_loss(pred[valid], per_sample_loss.detach()[valid])
