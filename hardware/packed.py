"""A bf16 Linear on a weight prepacked for oneDNN, for the frozen inference copies of two packages:
``training.dt_player`` (the server's Decision Transformer) and ``workers.appo_policy`` (the expert's
fast rollout path). Neither may import the other, so the kernel choice lives here, beside the bf16
decision it goes with.

``F.linear`` on a bf16 weight reorders the weight into oneDNN's blocked layout at every call;
``mkldnn._linear_pointwise`` on a weight reordered once skips that: 52 against 36 us for a
176 x 128 -> 384 Linear (a cpu-preset Decision Transformer's qkv), 173 against 96 us for
16 x 2304 -> 512 (the expert's fc), same bits (measured on Sapphire Rapids, 1 thread). A packed
weight is kept only where it gives exactly ``F.linear``'s answer on a probe, so the choice never
changes a result; elsewhere (a build without the kernel) the plain call runs.
"""

from __future__ import annotations

import functools
from typing import Callable, Optional

import torch
from torch.nn import functional as F


class Bf16Linear(torch.nn.Module):
    """A frozen Linear in bf16: input cast to bf16, bf16 weights, bf16 out (autocast's rule for a
    Linear), on a packed weight where torch has oneDNN's packed linear.

    The packed weight is an opaque tensor, which a trace cannot hold as a constant: a traced graph
    takes a module's packed weights as inputs (:func:`packed_weights`), and the module uses the same
    tensors, which the tracer then records as those inputs."""

    def __init__(self, linear: torch.nn.Linear):
        super().__init__()
        self.weight = torch.nn.Parameter(linear.weight.detach().to(torch.bfloat16), requires_grad=False)
        self.bias = None if linear.bias is None else torch.nn.Parameter(linear.bias.detach().to(torch.bfloat16), requires_grad=False)
        self.packed = _packed_weight(self.weight, self.bias)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["packed"] = None  # an opaque tensor, which can be neither copied nor pickled: packed again
        return state

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        self.packed = _packed_weight(self.weight, self.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(torch.bfloat16)
        if self.packed is not None:  # the kernel reads its input as contiguous
            return _packed_linear()(x.contiguous(), self.packed, self.bias)
        return F.linear(x, self.weight, self.bias)


def packed_weights(module: torch.nn.Module) -> tuple[torch.Tensor, ...]:
    """The packed weights of the :class:`Bf16Linear` modules in ``module``, in module order."""
    return tuple(m.packed for m in module.modules() if isinstance(m, Bf16Linear) and m.packed is not None)


def _linear_on_packed(x: torch.Tensor, packed: torch.Tensor, bias: Optional[torch.Tensor]) -> torch.Tensor:
    return torch.ops.mkldnn._linear_pointwise(x, packed, bias, "none", [], "")


@functools.cache
def _packed_linear() -> Callable:
    """oneDNN's linear on a packed weight, scripted (a trace cannot record the op's empty list of
    scalars; a scripted call inside it can)."""
    return torch.jit.script(_linear_on_packed)


def _packed_weight(weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor | None:
    mkldnn = torch.ops.mkldnn
    if not (torch.backends.mkldnn.is_available() and hasattr(mkldnn, "_reorder_linear_weight") and hasattr(mkldnn, "_linear_pointwise")):
        return None
    try:
        with torch.inference_mode():
            packed = mkldnn._reorder_linear_weight(weight, None)
            probe = torch.randn(3, 7, weight.shape[1], generator=torch.Generator().manual_seed(0)).to(torch.bfloat16)
            same = torch.equal(_packed_linear()(probe, packed, bias), F.linear(probe, weight, bias))
    except RuntimeError:  # a build without the kernel for this dtype or CPU
        return None
    return packed if same else None
