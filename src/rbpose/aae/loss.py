"""Bootstrapped L2 reconstruction loss of the Augmented Auto-Encoder (docs/algorithm.md §3)."""

from __future__ import annotations

import torch

__all__ = ["bootstrapped_l2"]


def bootstrapped_l2(output: torch.Tensor, target: torch.Tensor, fraction: float = 0.25) -> torch.Tensor:
    """Mean over the batch of the mean squared error of each image's worst ``fraction`` of pixels.

    ``output``, ``target``: (B, C, H, W) in [0, 1]. The per-pixel error is summed over channels; the
    ``ceil(fraction · H · W)`` largest per image are averaged. Returns a scalar tensor.
    """
    if output.shape != target.shape or output.ndim != 4:
        raise ValueError(f"output and target must be equal (B, C, H, W) shapes, got {tuple(output.shape)} "
                         f"and {tuple(target.shape)}")
    if not (0.0 < fraction <= 1.0):
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    err = (output.float() - target.float()).pow(2).sum(dim=1).flatten(1)  # (B, H·W)
    k = max(1, int(round(fraction * err.shape[1])))
    worst, _ = torch.topk(err, k, dim=1, sorted=False)
    return worst.mean()
