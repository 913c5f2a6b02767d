"""Batched MLP ensembles: E independent networks evaluated in one matmul per layer."""

from __future__ import annotations

import math

import torch
from torch import nn


class EnsembleMLP(nn.Module):
    """E MLPs in_dim → [hidden_dim] × hidden_depth → out_dim with ReLU, stored as (E, in, out) weights.

    One ``baddbmm`` per layer runs every member at once; this is what makes SAC's twin critics and the
    reward ensemble cheap on a CPU, where per-member kernel launches dominate small networks.
    """

    def __init__(
        self, ensemble: int, in_dim: int, out_dim: int, hidden_dim: int, hidden_depth: int,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        dims = [in_dim] + [hidden_dim] * hidden_depth + [out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:]):
            # PyTorch's nn.Linear default init, drawn per member.
            bound = 1.0 / math.sqrt(fan_in)
            w = torch.empty(ensemble, fan_in, fan_out).uniform_(-bound, bound, generator=generator)
            b = torch.empty(ensemble, 1, fan_out).uniform_(-bound, bound, generator=generator)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))
        self.ensemble = ensemble

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """x (E, B, in) or (B, in) shared by all members → (E, B, out).

        ``detach_params`` evaluates without building gradients for this network's own weights (SAC's
        actor step needs dQ/da, not dQ/dθ).
        """
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.ensemble, -1, -1)  # (E, B, in), a view
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if detach_params:
                w, b = w.detach(), b.detach()
            x = torch.baddbmm(b, x, w)  # (E, B, out)
            if i < n - 1:
                x = torch.relu(x)
        return x
