"""Adam over parameters stacked along an agent dimension, with per-agent arithmetic.

:class:`~mmprl_rl.agents.DDPGEnsemble` trains n agents on ``[n, ...]`` tensors with one
``torch.optim.Adam(fused=True)`` over them (Adam is elementwise, so that is n independent
Adams). Its ``step()`` on the stacked tensors would give agent ``i`` a result that depends
on ``n``: the fused CPU kernel handles the last ``numel % vector_width`` elements of each
tensor in a scalar loop that rounds differently from its vector loop (by one ulp,
measured), and which agent's elements fall there moves with ``n``.
:class:`PerAgentAdam` therefore hands that kernel, ``torch._fused_adam_`` (what
``Adam(fused=True).step()`` calls), one view per agent of every parameter and Adam moment,
so each agent's arithmetic is that of a lone fused Adam on its own parameters whatever the
ensemble's size (what lets a run split its agents over processes and still give the same
map; tested). The lists of views are kept from step to step and the agents' views of a
tensor share its step counter, which makes the step as fast as ``Adam.step()`` on the
stacked tensors and faster than ``Adam.step()`` over per-agent views as parameters of their
own (measured in docs/agents.md, "Per-agent Adam").

``torch._fused_adam_`` is private torch API, so it is used only on the torch versions it
was checked against (:func:`fused_kernel_available`). Elsewhere the step is the public
``optimizer.step()`` on the stacked tensors: the same update up to float rounding (tested),
but then an agent's result depends on the ensemble's size at that rounding level.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

__all__ = ["PerAgentAdam", "fused_kernel_available"]

# torch minor versions whose private ``torch._fused_adam_`` signature and Adam state layout
# (``step``, ``exp_avg``, ``exp_avg_sq``) the kernel step was checked against
_KERNEL_TORCH = ((2, 13), (2, 14))


def fused_kernel_available() -> bool:
    """Whether the per-agent kernel step may be used with the installed torch."""
    version = tuple(int(p) for p in torch.__version__.split("+")[0].split(".")[:2])
    return version in _KERNEL_TORCH and hasattr(torch, "_fused_adam_")


class PerAgentAdam:
    """One fused Adam over stacked ``[n, ...]`` parameters, stepped agent by agent.

    Args:
        groups: ``(stacked parameters, learning rate)`` per parameter group (e.g. actor,
            critic); every tensor has the agent dimension first.
        num_agents: n.

    Keyword Args:
        use_kernel: Step through the per-agent kernel (``None``: where
            :func:`fused_kernel_available`, else with a warning the public step);
            ``False``: the public ``optimizer.step()`` on the stacked tensors.

    Attributes:
        optimizer: The ``torch.optim.Adam(fused=True)`` over the stacked parameters; it
            holds the state in its usual layout (``state_dict`` / ``load_state_dict``
            work as usual, for either step).
        use_kernel: Which step is taken (may be switched between steps).
    """

    def __init__(self, groups: Sequence[tuple[Sequence[Tensor], float]], num_agents: int, *,
                 use_kernel: bool | None = None) -> None:
        self.num_agents = int(num_agents)
        self.optimizer = torch.optim.Adam(
            [{"params": list(params), "lr": lr} for params, lr in groups], fused=True)
        self._params = [p for group in self.optimizer.param_groups for p in group["params"]]
        if use_kernel is None:
            use_kernel = fused_kernel_available()
            if not use_kernel:
                warnings.warn(f"PerAgentAdam: the per-agent fused kernel step is not checked "
                              f"for torch {torch.__version__}; using Adam.step() on the "
                              f"stacked tensors (agents then depend on the ensemble size at "
                              f"float rounding level)", RuntimeWarning, stacklevel=2)
        elif use_kernel and not fused_kernel_available():
            raise RuntimeError(f"PerAgentAdam: the per-agent fused kernel step is not checked "
                               f"for torch {torch.__version__}; pass use_kernel=None or False")
        self.use_kernel = bool(use_kernel)
        self._views: list[dict[str, list[Tensor]]] | None = None

    def step(self, grads: Sequence[Tensor]) -> None:
        """One Adam step from the gradients of the stacked parameters (in group order)."""
        if len(grads) != len(self._params):
            raise ValueError(f"PerAgentAdam.step: {len(self._params)} gradients needed, got "
                             f"{len(grads)}")
        if not self.use_kernel:
            for p, g in zip(self._params, grads, strict=True):
                p.grad = g
            self.optimizer.step()
            self.optimizer.zero_grad(set_to_none=True)
            self._views = None  # the public step may have created the state
            return
        start = 0
        for group, views in zip(self.optimizer.param_groups, self._agent_views(), strict=True):
            stop = start + len(group["params"])
            beta1, beta2 = group["betas"]
            torch._foreach_add_(views["steps"], 1)
            torch._fused_adam_(
                views["params"], [v for g in grads[start:stop] for v in g.unbind(0)],
                views["exp_avg"], views["exp_avg_sq"], [], views["agent_steps"],
                amsgrad=group["amsgrad"], lr=group["lr"], beta1=beta1, beta2=beta2,
                weight_decay=group["weight_decay"], eps=group["eps"],
                maximize=group["maximize"], grad_scale=None, found_inf=None)
            start = stop

    def _agent_views(self) -> list[dict[str, list[Tensor]]]:
        """Per parameter group: per-agent views of parameters and Adam moments (cached)."""
        if self._views is not None:
            return self._views
        state = self.optimizer.state
        views = []
        for group in self.optimizer.param_groups:
            if group["amsgrad"] or group["capturable"] or group["differentiable"]:
                raise ValueError("PerAgentAdam's kernel step supports plain fused Adam only")
            for p in group["params"]:
                if len(state[p]) == 0:  # as Adam._init_group creates it for fused=True
                    state[p]["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                    state[p]["exp_avg"] = torch.zeros_like(p,
                                                           memory_format=torch.preserve_format)
                    state[p]["exp_avg_sq"] = torch.zeros_like(
                        p, memory_format=torch.preserve_format)
            ps = group["params"]
            views.append({
                "params": [v for p in ps for v in p.detach().unbind(0)],
                "exp_avg": [v for p in ps for v in state[p]["exp_avg"].unbind(0)],
                "exp_avg_sq": [v for p in ps for v in state[p]["exp_avg_sq"].unbind(0)],
                "steps": [state[p]["step"] for p in ps],
                # the kernel only reads the step: every agent's view shares its tensor's
                "agent_steps": [state[p]["step"] for p in ps for _ in range(self.num_agents)],
            })
        self._views = views
        return views

    def state_dict(self) -> dict[str, Any]:
        """The optimizer's state dict."""
        return self.optimizer.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Loads an optimizer state dict (the state tensors are then new ones)."""
        self.optimizer.load_state_dict(state)
        self._views = None
