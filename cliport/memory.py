"""Training memory: activation checkpointing of the streams, the Adam implementation, and Adam
applied inside the backward pass.

* :func:`apply_activation_checkpointing` wraps the stream modules of a policy (or the residual
  and U-Net blocks inside them) with ``torch.utils.checkpoint`` (non-reentrant), through
  torch's ``checkpoint_wrapper``: their activations are recomputed during the backward pass
  instead of being kept from the forward pass. Losses and gradients are those of the plain
  model (the recomputation runs the same operations on the same inputs, under the same autocast
  state and random-number state); ``state_dict()`` keys are unchanged, so checkpoints written
  with it load without it and the other way round. BatchNorm running statistics are updated
  once per forward pass, as without checkpointing (the recomputation restores them).
* :func:`make_adam` builds the training loop's Adam with an explicit implementation:
  ``for-loop`` (one parameter at a time, torch's default on CPU), ``foreach`` (multi-tensor
  kernels; torch's default on CUDA, which allocate temporaries the size of all parameters
  together), or ``fused`` (one kernel per parameter group, no temporaries).
* :class:`OptimizerInBackward` steps each parameter as soon as its gradient has been
  accumulated (``Tensor.register_post_accumulate_grad_hook``) and frees that gradient at once,
  so the gradients of all parameters never exist together. It presents the state dict of one
  Adam over all the parameters, so checkpoints are interchangeable with the normal step.

``bench/README.md`` ("Training memory") gives the measured memory and speed of each.
"""
from __future__ import annotations

import contextlib
from functools import partial
from typing import Iterable, Sequence

import torch
from torch import nn

__all__ = [
    "CHECKPOINT_LEVELS",
    "ADAM_IMPLS",
    "DEFAULT_ADAM_IMPL",
    "apply_activation_checkpointing",
    "checkpointed_modules",
    "make_adam",
    "OptimizerInBackward",
    "check_in_backward",
    "load_adam_state",
]

#: ``streams``: each stream (spatial, semantic) of every FCN is one recomputed segment.
#: ``blocks``: each residual block (ConvBlock, IdentityBlock) and U-Net up step (Up) inside the
#: streams is one segment; frozen encoders, whose outputs need no gradient, are not recomputed.
#: ``nested``: both: a stream keeps only its input from the forward pass, and its recomputation
#: keeps only its blocks' inputs, so the backward pass of a stream holds the activations of one
#: block at a time (each block runs three times per step instead of two).
CHECKPOINT_LEVELS = ("streams", "blocks", "nested")

#: Adam implementations of :func:`make_adam`.
ADAM_IMPLS = ("for-loop", "foreach", "fused")
#: Chosen by measurement (bench/README.md, "Training memory"): the same numbers as ``for-loop``
#: to float rounding, no full-size temporaries (``foreach`` allocates them), and the fastest step.
DEFAULT_ADAM_IMPL = "fused"


# ----------------------------------------------------------------------------- checkpointing


def _segment_types(level: str) -> tuple[type, ...]:
    from cliport.streams.blocks import ConvBlock, IdentityBlock, Up
    from cliport.streams.spatial import Stream

    streams, blocks = (Stream,), (ConvBlock, IdentityBlock, Up)
    types = {"streams": streams, "blocks": blocks, "nested": streams + blocks}.get(level)
    if types is not None:
        return types
    raise ValueError(f"activation checkpointing: expected one of {', '.join(CHECKPOINT_LEVELS)}, got {level!r}")


def _wrapped_types() -> tuple[type, ...]:
    from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import CheckpointWrapper

    return (CheckpointWrapper,)


class _KeepRunningStats:
    """Restores the BatchNorm running statistics of a segment after its recomputation, so that
    they are updated once per forward pass (the recomputation runs the forward pass again)."""

    def __init__(self, module: nn.Module):
        self.norms = [m for m in module.modules()
                      if isinstance(m, nn.modules.batchnorm._NormBase) and m.track_running_stats]
        self.saved: list[tuple[torch.Tensor, torch.Tensor]] = []

    def __enter__(self):
        self.saved = [(buf, buf.detach().clone()) for m in self.norms if m.training
                      for buf in (m.running_mean, m.running_var, m.num_batches_tracked) if buf is not None]
        return self

    def __exit__(self, *exc):
        with torch.no_grad():
            for buf, value in self.saved:
                buf.copy_(value)
        self.saved = []
        return False


def _contexts(module: nn.Module):
    # torch.utils.checkpoint's context_fn: (context of the forward pass, context of the recomputation)
    return contextlib.nullcontext(), _KeepRunningStats(module)


def _checkpoint_wrapper(module: nn.Module) -> nn.Module:
    from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import CheckpointImpl, checkpoint_wrapper

    return checkpoint_wrapper(module, checkpoint_impl=CheckpointImpl.NO_REENTRANT,
                              context_fn=partial(_contexts, module))


def checkpointed_modules(policy: nn.Module) -> list[str]:
    """Names (as in ``named_modules()``) of the checkpointed segments of ``policy``."""
    wrapped = _wrapped_types()
    return [name for name, m in policy.named_modules() if isinstance(m, wrapped)]


def apply_activation_checkpointing(policy: nn.Module, level: str = "streams") -> list[str]:
    """Recompute the activations of ``policy``'s streams in the backward pass instead of keeping
    them (``level``: ``streams``, ``blocks`` or ``nested``, see :data:`CHECKPOINT_LEVELS`).

    Wraps the modules in place with torch's ``checkpoint_wrapper`` (non-reentrant
    ``torch.utils.checkpoint``): segments whose inputs need no gradient (the image; a frozen
    encoder's features) still give their trainable parameters gradients. ``state_dict()`` keys
    are unchanged. Returns the names of the wrapped modules; raises ``ValueError`` when the
    policy has no module of that level or is already checkpointed.
    """
    from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import (
        apply_activation_checkpointing as apply_wrappers,
    )

    types = _segment_types(level)
    if checkpointed_modules(policy):
        raise ValueError("activation checkpointing: this policy is already checkpointed")
    apply_wrappers(policy, checkpoint_wrapper_fn=_checkpoint_wrapper, check_fn=lambda m: isinstance(m, types))
    names = checkpointed_modules(policy)
    if not names:
        kinds = ", ".join(t.__name__ for t in types)
        raise ValueError(f"activation checkpointing ({level}): {type(policy).__name__} has no {kinds} module to wrap")
    return names


# ----------------------------------------------------------------------------- optimizer


def _impl_flags(impl: str) -> dict:
    flags = {"for-loop": {"foreach": False, "fused": False},
             "foreach": {"foreach": True, "fused": False},
             "fused": {"foreach": False, "fused": True}}.get(impl)
    if flags is None:
        raise ValueError(f"Adam implementation: expected one of {', '.join(ADAM_IMPLS)}, got {impl!r}")
    return flags


def make_adam(params: Iterable[nn.Parameter], lr: float, impl: str = DEFAULT_ADAM_IMPL) -> torch.optim.Adam:
    """``torch.optim.Adam(params, lr)`` with the implementation ``impl`` (:data:`ADAM_IMPLS`)."""
    return torch.optim.Adam(list(params), lr=lr, **_impl_flags(impl))


def load_adam_state(optimizer, state_dict: dict, impl: str) -> None:
    """Load an Adam state dict written with any implementation into ``optimizer`` keeping
    ``impl``'s flags (``Optimizer.load_state_dict`` would otherwise take the saved ones)."""
    flags = _impl_flags(impl)
    groups = [{**g, **flags} for g in state_dict["param_groups"]]
    optimizer.load_state_dict({"state": state_dict["state"], "param_groups": groups})


def check_in_backward(*, amp: str | None, world: int) -> None:
    """Refuse the combinations the optimizer-in-backward step cannot serve (``ValueError``)."""
    if amp == "fp16":
        raise ValueError("--optimizer-in-backward cannot be used with --amp fp16: the gradient scaler must see "
                         "every gradient (to unscale them and skip steps with inf/NaN) before any step; "
                         "use --amp bf16, which needs no scaler, or the normal step")
    if world > 1:
        raise ValueError("--optimizer-in-backward cannot be used with data-parallel training (WORLD_SIZE > 1): "
                         "the step would apply each process's own gradient before DistributedDataParallel "
                         "averages them; use the normal step")


class OptimizerInBackward:
    """Adam applied to each parameter inside the backward pass, as soon as its gradient for the
    batch has been accumulated; the gradient is freed right after.

    Every parameter must receive its gradient in one ``backward()`` per step (true of the policy
    losses: one backward of the total, or one per head over disjoint parameters); the update is
    then that of one Adam over all parameters. ``step()`` and ``zero_grad()`` are no-ops, there
    for the training loop's sake. ``state_dict()``/``load_state_dict()`` use the layout of
    ``torch.optim.Adam(params)``, so checkpoints move freely between this and the normal step.
    :meth:`remove` takes the hooks off.
    """

    def __init__(self, params: Sequence[nn.Parameter], lr: float, impl: str = DEFAULT_ADAM_IMPL):
        self.params = list(params)
        if len({id(p) for p in self.params}) != len(self.params):
            raise ValueError("OptimizerInBackward: a parameter is listed twice")
        self.impl = impl
        self.optimizers = [make_adam([p], lr, impl) for p in self.params]
        self._handles = [p.register_post_accumulate_grad_hook(partial(self._apply, opt))
                         for p, opt in zip(self.params, self.optimizers)]

    @staticmethod
    def _apply(optimizer: torch.optim.Adam, param: torch.Tensor) -> None:
        optimizer.step()
        param.grad = None

    def step(self, closure=None):  # the updates already happened in backward
        if closure is not None:
            raise ValueError("OptimizerInBackward.step takes no closure")

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            p.grad = None

    @property
    def param_groups(self) -> list[dict]:
        group = {k: v for k, v in self.optimizers[0].param_groups[0].items() if k != "params"} if self.optimizers else {}
        return [{**group, "params": self.params}]

    def state_dict(self) -> dict:
        state = {}
        group: dict = {}
        for i, opt in enumerate(self.optimizers):
            sd = opt.state_dict()
            group = {k: v for k, v in sd["param_groups"][0].items() if k != "params"}
            if 0 in sd["state"]:
                state[i] = sd["state"][0]
        return {"state": state, "param_groups": [{**group, "params": list(range(len(self.params)))}]}

    def load_state_dict(self, state_dict: dict) -> None:
        groups = state_dict["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            n = sum(len(g["params"]) for g in groups)
            raise ValueError(f"optimizer state for {n} parameters in {len(groups)} groups, expected one group "
                             f"of {len(self.params)}")
        group = {k: v for k, v in groups[0].items() if k != "params"}
        for idx, opt in zip(groups[0]["params"], self.optimizers):
            state = {0: state_dict["state"][idx]} if idx in state_dict["state"] else {}
            load_adam_state(opt, {"state": state, "param_groups": [{**group, "params": [0]}]}, self.impl)

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []
