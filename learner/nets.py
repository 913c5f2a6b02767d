"""Batched MLP ensembles: E independent networks held as ``(E, in, out)`` weights, one GEMM per member."""

from __future__ import annotations

import math

import torch
from torch import nn

#: Rows per member and block inside a no-grad forward: activations of 4,096 x 256 floats stay in cache.
_INFER_ROWS = 4096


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
    """E MLPs ``in_dim -> [hidden_dim] x hidden_depth -> out_dim`` held as ``(E, in, out)`` weights.

    The one ensemble network of the project: SAC's twin critics (ReLU, linear output) and the reward
    ensemble (leaky ReLU, tanh output). With gradients, a shared input's first layer is one GEMM for
    all members and every later layer one ``ensemble_linear``; without, members run one by one over
    cache-sized blocks of rows (1.3x faster for relabeling and pseudo-labeling: 11.0 vs 14.6 s for 3
    members on 1M rows here).
    """

    def __init__(
        self, ensemble: int, in_dim: int, out_dim: int, hidden_dim: int, hidden_depth: int,
        generator: torch.Generator | None = None, slope: float = 0.0, tanh_output: bool = False,
        scalar: bool = False,
    ):  # fmt: skip
        super().__init__()
        dims = [in_dim] + [hidden_dim] * hidden_depth + [out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:]):
            # PyTorch's nn.Linear default init, U(-1/sqrt(in), 1/sqrt(in)), drawn per member (as B-Pref has).
            bound = 1.0 / math.sqrt(fan_in)
            w = torch.empty(ensemble, fan_in, fan_out).uniform_(-bound, bound, generator=generator)  # (E, in, out)
            b = torch.empty(ensemble, 1, fan_out).uniform_(-bound, bound, generator=generator)  # (E, 1, out)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))
        self.ensemble = ensemble
        self.slope = slope  # hidden activation: 0 is ReLU, > 0 leaky ReLU
        self.tanh_output = tanh_output
        self.scalar = scalar and out_dim == 1  # (E, B) instead of (E, B, 1)

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """``x`` ``(B, in)`` shared by all members or ``(E, B, in)`` -> ``(E, B, out)`` (``(E, B)`` if scalar).

        ``detach_params`` builds no gradients for this network's own weights (SAC's actor step needs
        dQ/da, not dQ/dθ).
        """
        if not torch.is_grad_enabled():
            return self._infer(x)
        params = [(w.detach(), b.detach()) if detach_params else (w, b) for w, b in zip(self.weights, self.biases)]
        w0, b0 = params[0]
        if x.dim() == 2:
            # One GEMM for all members on a shared input: (B, in) @ (in, E*H) -> (B, E, H) -> (E, B, H).
            e, d, hdim = w0.shape
            h = (x @ w0.permute(1, 0, 2).reshape(d, e * hdim)).view(-1, e, hdim).transpose(0, 1) + b0
        else:
            h = ensemble_linear(x, w0, b0)  # (E, B, H)
        for w, b in params[1:]:
            h = ensemble_linear(h, w, b, leaky_slope=self.slope)  # act(h) @ w + b: (E, B, out)
        h = torch.tanh(h) if self.tanh_output else h
        return h.squeeze(-1) if self.scalar else h

    def _infer(self, x: torch.Tensor) -> torch.Tensor:
        """No-grad forward, member by member over blocks of rows small enough to stay in cache."""
        m = x.shape[-2]
        out = x.new_empty(self.ensemble, m, self.weights[-1].shape[-1])  # (E, B, out)
        last = len(self.weights) - 1
        for k in range(self.ensemble):
            xk = x if x.dim() == 2 else x[k]
            for i in range(0, m, _INFER_ROWS):
                h = xk[i : i + _INFER_ROWS]
                for j, (w, b) in enumerate(zip(self.weights, self.biases)):
                    h = torch.addmm(b[k], h, w[k])
                    if j < last:
                        torch.nn.functional.leaky_relu(h, self.slope, inplace=True)
                out[k, i : i + len(h)] = torch.tanh(h) if self.tanh_output else h
        return out.squeeze(-1) if self.scalar else out

    def member(self, e: int) -> nn.Sequential:
        """Member ``e`` as a plain ``nn.Sequential`` copy (for checks and export)."""
        layers: list[nn.Module] = []
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            lin = nn.Linear(w.shape[1], w.shape[2])
            with torch.no_grad():
                lin.weight.copy_(w[e].T)
                lin.bias.copy_(b[e, 0])
            layers.append(lin)
            if i < last:
                layers.append(nn.LeakyReLU(self.slope) if self.slope else nn.ReLU())
            elif self.tanh_output:
                layers.append(nn.Tanh())
        return nn.Sequential(*layers)
