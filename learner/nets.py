"""Batched MLP ensembles: E independent networks evaluated in one matmul per layer."""

from __future__ import annotations

import math

import torch
from torch import nn


class _EnsembleLinear(torch.autograd.Function):
    """``act(x) (E, M, in) @ w (E, in, out) + b (E, 1, out)`` with one GEMM per member, both directions.

    On CPU (MKL) a loop of E plain GEMMs beats one batched ``bmm``/``baddbmm`` by 1.3-1.4x at reward-model
    sizes (measured here: 65 vs 81-92 ms for 3 x 12,800 x 256 x 256, forward and both gradients). With a
    leaky-ReLU slope, the activation is applied to ``x`` in place and its gradient is taken in place
    on the input gradient: at 50-600 MB a tensor, every fresh buffer costs as much as the pass itself.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, slope: float | None) -> torch.Tensor:
        if slope is not None:
            # In place: x is a previous layer's output that no other op kept; if one had, autograd's
            # version check would refuse the backward instead of computing a wrong gradient.
            x = torch.nn.functional.leaky_relu_(x, slope)
        out = x.new_empty(x.shape[0], x.shape[1], w.shape[2])
        for e in range(x.shape[0]):
            torch.addmm(b[e], x[e], w[e], out=out[e])
        ctx.save_for_backward(x, w)
        ctx.slope = slope
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, w = ctx.saved_tensors
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            gx = x.new_empty(x.shape)
            for e in range(x.shape[0]):
                torch.mm(grad[e], w[e].T, out=gx[e])
            if ctx.slope is not None:  # x holds the activation's output, whose sign is its input's
                torch.ops.aten.leaky_relu_backward.grad_input(gx, x, ctx.slope, True, grad_input=gx)
        if ctx.needs_input_grad[1]:
            gw = w.new_empty(w.shape)
            for e in range(x.shape[0]):
                torch.mm(x[e].T, grad[e], out=gw[e])
        if ctx.needs_input_grad[2]:
            gb = grad.sum(1, keepdim=True)
        return gx, gw, gb, None


def ensemble_linear(
    x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, leaky_slope: float | None = None
) -> torch.Tensor:
    """Per-member affine map of ``(E, M, in)`` inputs: ``(E, in, out)`` weights, ``(E, 1, out)`` biases.

    With ``leaky_slope``, computes ``leaky_relu(x) @ w + b`` and overwrites ``x`` with ``leaky_relu(x)``.
    """
    return _EnsembleLinear.apply(x, w, b, leaky_slope)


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
