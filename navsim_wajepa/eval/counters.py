"""What a pass of a model costs, counted at the operator level: FLOPs per component (``count_flops``) and the
bytes of the tensors it keeps alive (``LiveTensorBytes``). Both work on any device; ``wajepa profile`` and
``scripts/bench_checkpointing.py`` are built on them."""

from __future__ import annotations

import dataclasses
import weakref
from functools import partial
from typing import Any, Callable, Dict, List, Mapping, Optional

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

OTHER = "other"  # operators outside every named component: losses, projections between components, the optimiser
_TAG = "navsim_wajepa_component"  # key of the component in an autograd node's metadata


def _register_cpu_attention_flops() -> None:
    """torch counts the CUDA SDPA kernels but not the CPU one, which would leave attention out of
    every CPU figure: count it with torch's own SDPA formulas."""
    from torch.utils import flop_counter

    aten = torch.ops.aten
    forward = getattr(aten, "_scaled_dot_product_flash_attention_for_cpu", None)
    backward = getattr(aten, "_scaled_dot_product_flash_attention_for_cpu_backward", None)
    if forward is not None and forward not in flop_counter.flop_registry:
        @flop_counter.register_flop_formula(forward)
        def _cpu_sdpa(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs):
            return flop_counter.sdpa_flop_count(query_shape, key_shape, value_shape)
    if backward is not None and backward not in flop_counter.flop_registry:
        @flop_counter.register_flop_formula(backward)
        def _cpu_sdpa_backward(grad_out_shape, query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs):
            return flop_counter.sdpa_backward_flop_count(grad_out_shape, query_shape, key_shape, value_shape)


class ComponentFlops(TorchDispatchMode):
    """FLOPs of every operator (torch's own formulas, ``torch.utils.flop_counter.flop_registry``), in total,
    per component and in attention, forward and backward alike.

    A forward operator counts to the innermost named component module running. When a component's forward
    returns, the autograd nodes it created are tagged with its name; a backward operator counts to the
    component whose node is executing (``torch._C._current_autograd_node``), and so does the recomputation
    of a checkpointed block, which runs inside that node's backward. (torch's ``FlopCounterMode`` attributes
    by the module stack alone, which is empty in the backward of a checkpointed block and counts a module
    called with another module's weights, such as the EMA target through the multi-view wrapper, to the
    wrapper.)"""

    def __init__(self, components: Optional[Mapping[str, torch.nn.Module]] = None) -> None:
        super().__init__()
        from torch.utils.flop_counter import flop_registry

        _register_cpu_attention_flops()
        self._registry = flop_registry
        self.total = 0.0
        self.attention = 0.0
        self.by_component: Dict[str, float] = {}
        self._stack: List[str] = []
        self._hooks = []
        for name, module in (components or {}).items():
            self._hooks.append(module.register_forward_pre_hook(partial(self._enter, name)))
            self._hooks.append(module.register_forward_hook(partial(self._leave, name), always_call=True))
        self._current_node = getattr(torch._C, "_current_autograd_node", lambda: None)

    def _enter(self, name: str, module, args) -> None:
        self._stack.append(name)

    def _leave(self, name: str, module, args, output) -> None:
        self._stack.pop()
        for item in _tensors_in(output):
            if item.grad_fn is not None:
                _tag_graph(item.grad_fn, name)

    def remove_hooks(self) -> None:
        for hook in self._hooks:
            hook.remove()
        self._hooks.clear()

    def _component(self) -> str:
        if self._stack:
            return self._stack[-1]
        node = self._current_node()
        return node.metadata.get(_TAG, OTHER) if node is not None else OTHER

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        formula = self._registry.get(func._overloadpacket)
        if formula is None and func is not torch.ops.prim.device.default:
            with self:  # a composite operator without a formula: count what it is made of, as FlopCounterMode
                decomposed = func.decompose(*args, **kwargs)
            if decomposed is not NotImplemented:
                return decomposed
        out = func(*args, **kwargs)
        if formula is not None:
            flops = float(formula(*args, **kwargs, out_val=out))
            self.total += flops
            name = self._component()
            self.by_component[name] = self.by_component.get(name, 0.0) + flops
            if "attention" in func._overloadpacket.__name__:
                self.attention += flops
        return out


def _tensors_in(value: Any) -> List[torch.Tensor]:
    """The tensors in a module's output: in containers and in dataclasses (``PredictorOutput``)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return [t for f in dataclasses.fields(value) for t in _tensors_in(getattr(value, f.name))]
    if isinstance(value, (list, tuple)):
        return [t for item in value for t in _tensors_in(item)]
    if isinstance(value, dict):
        return [t for item in value.values() for t in _tensors_in(item)]
    return [value] if isinstance(value, torch.Tensor) else []


def _tag_graph(root, name: str) -> None:
    """Tag ``root`` and the untagged nodes behind it with ``name``; stop at tagged ones (an earlier
    component's) and at the leaves."""
    pending = [root]
    while pending:
        node = pending.pop()
        if node is None or _TAG in node.metadata:
            continue
        node.metadata[_TAG] = name
        pending.extend(next_node for next_node, _ in node.next_functions)


def count_flops(fn: Callable[[], Any], components: Optional[Mapping[str, torch.nn.Module]] = None) -> Dict[str, Any]:
    """FLOPs of one call of ``fn``: total, per named component (``components``: name -> module; the rest is
    ``OTHER``; the parts sum to the total) and in attention (every SDPA kernel, forward and backward)."""
    counter = ComponentFlops(components)
    try:
        with counter:
            fn()
    finally:
        counter.remove_hooks()
    return {"total": counter.total, "by_component": dict(counter.by_component), "attention": counter.attention}


class LiveTensorBytes(TorchDispatchMode):
    """Bytes of the tensor storages allocated while the mode is on and still alive, and their peak: on any
    device, without the allocator's caching or fragmentation. An operator's output is an allocation when its
    schema says it aliases nothing (views and in-place results reuse a storage: not counted, so neither
    are the weights and the inputs). ``live`` read between the forward and the backward pass is what
    autograd holds for the backward: the activation memory that activation checkpointing trades for
    recomputation."""

    def __init__(self) -> None:
        super().__init__()
        self.live = 0
        self.peak = 0
        self._tracked: Dict[int, Any] = {}

    def _release(self, key: int, nbytes: int) -> None:
        if self._tracked.pop(key, None) is not None:
            self.live -= nbytes

    def _track(self, tensor: torch.Tensor) -> None:
        storage = tensor.untyped_storage()
        key, nbytes = id(storage), storage.nbytes()
        if key in self._tracked or nbytes == 0:
            return
        # torch keeps a storage's Python object alive while any tensor uses the storage, so the callback
        # runs when the memory is freed.
        self._tracked[key] = weakref.ref(storage, partial(lambda k, n, _: self._release(k, n), key, nbytes))
        self.live += nbytes
        self.peak = max(self.peak, self.live)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        returns = func._schema.returns
        values = out if isinstance(out, (tuple, list)) and len(returns) > 1 else (out,)
        for ret, value in zip(returns, values):
            if ret.alias_info is None:
                for item in tree_leaves(value):
                    if isinstance(item, torch.Tensor) and item.device.type != "meta":
                        self._track(item)
        return out
