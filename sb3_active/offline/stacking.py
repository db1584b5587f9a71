"""The machinery of stacked training: ``K`` models' copies of one network held as *one* tensor per
parameter, with a leading ``K · r`` dimension (``r`` rows per model: 1 for an actor layer, ``n_critics``
for a critic ensemble), so that ``K`` gradient steps run as one, through batched matrix products.

* :class:`Slot`: one stacked parameter and the per-model tensors it was gathered from (an ``nn.Linear``
  weight is stored transposed, ``(in, out)``, as ``EnsembleMLP`` keeps it); it copies values, and Adam
  moments, back to the models.
* :class:`StackedMLP`: an MLP whose layers are slots, evaluated by ``EnsembleMLP``'s own forward.
* :class:`StackedAdam`: Adam over slots with a learning rate per model, the same update as
  ``torch.optim.Adam`` (to float rounding), its moments and step counts taken from, and given back to,
  each model's optimizer.

The algorithms' stacked gradient steps (``sb3_active.offline.stacked``) are built from these.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch as th
from torch import nn

from sb3_active.offline.networks import EnsembleMLP

__all__ = ["Slot", "StackedAdam", "StackedMLP", "ensemble_slots", "linear_slots", "per_member"]

Gather = Callable[[list[th.Tensor]], th.Tensor]
Scatter = Callable[[th.Tensor, list[th.Tensor]], list[th.Tensor]]


class Slot:
    """One stacked parameter: ``K`` models' tensors ``sources[k]`` laid out as rows ``k·r … (k+1)·r``.

    :param sources: per model, the tensors this slot holds (one, or several side by side, e.g. the mean
        and log-std heads of a SAC actor)
    :param gather: the model's tensors -> its ``(r, ...)`` block
    :param scatter: ``(block, sources)`` -> the block cut back into tensors shaped like ``sources``
    :param requires_grad: a trained parameter (``False``: a target network's copy)
    """

    def __init__(
        self, sources: Sequence[list[th.Tensor]], gather: Gather, scatter: Scatter, requires_grad: bool = True
    ) -> None:
        self.sources = [list(s) for s in sources]
        self.gather = gather
        self.scatter = scatter
        with th.no_grad():
            blocks = [gather([t.detach() for t in src]) for src in self.sources]
        self.rows = int(blocks[0].shape[0])
        self.param = nn.Parameter(th.cat(blocks).contiguous(), requires_grad=requires_grad)
        #: whether the models' tensors are views of the stacked rows (:meth:`bind`)
        self.bound = False

    @property
    def n_models(self) -> int:
        return len(self.sources)

    def block(self, k: int, tensor: th.Tensor | None = None) -> th.Tensor:
        """Model ``k``'s rows of ``tensor`` (default: the stacked parameter)."""
        t = self.param if tensor is None else tensor
        return t[k * self.rows : (k + 1) * self.rows]

    def bind(self) -> None:
        """Make the models' tensors views of their stacked rows, so that they see every stacked update without a
        copy (an actor that acts between stacked steps); :meth:`unbind` gives them their own memory again."""
        if self.bound:
            return
        with th.no_grad():
            for k, srcs in enumerate(self.sources):
                for target, view in zip(srcs, self.scatter(self.block(k).detach(), srcs), strict=True):
                    target.data = view
        self.bound = True

    def unbind(self) -> None:
        if not self.bound:
            return
        for srcs in self.sources:
            for target in srcs:
                target.data = target.data.clone(memory_format=th.contiguous_format)
        self.bound = False

    def write_back(self, models: Sequence[int] | None = None) -> None:
        """Copy the stacked values into the models' own tensors (all models, or those listed)."""
        if self.bound:
            return  # the models' tensors are the stacked rows
        with th.no_grad():
            for k in range(self.n_models) if models is None else models:
                for target, value in zip(self.sources[k], self.scatter(self.block(k).detach(), self.sources[k]),
                                         strict=True):
                    target.copy_(value)


def _transpose_gather(ts: list[th.Tensor]) -> th.Tensor:
    return th.cat([t.t() for t in ts], dim=1).unsqueeze(0)  # nn.Linear (out, in) -> (1, in, sum out)


def _transpose_scatter(block: th.Tensor, sources: list[th.Tensor]) -> list[th.Tensor]:
    parts = block[0].split([t.shape[0] for t in sources], dim=1)
    return [p.t() for p in parts]


def _bias_gather(ts: list[th.Tensor]) -> th.Tensor:
    return th.cat([t.reshape(-1) for t in ts]).view(1, 1, -1)


def _bias_scatter(block: th.Tensor, sources: list[th.Tensor]) -> list[th.Tensor]:
    parts = block.reshape(-1).split([t.numel() for t in sources])
    return [p.view_as(t) for p, t in zip(parts, sources, strict=True)]


def _same_gather(ts: list[th.Tensor]) -> th.Tensor:
    (t,) = ts
    return t


def _same_scatter(block: th.Tensor, sources: list[th.Tensor]) -> list[th.Tensor]:
    return [block]


def _row_gather(ts: list[th.Tensor]) -> th.Tensor:
    (t,) = ts
    return t.reshape(1, 1, -1)


def _row_scatter(block: th.Tensor, sources: list[th.Tensor]) -> list[th.Tensor]:
    return [block.reshape(sources[0].shape)]


def linear_slots(
    layers: Sequence[Sequence[nn.Linear]], requires_grad: bool = True
) -> tuple[Slot, Slot]:
    """A weight slot ``(K, in, sum out)`` and a bias slot ``(K, 1, sum out)`` from ``K`` models' linear
    layers (several layers per model side by side: heads that read the same input)."""
    weight = Slot([[lin.weight for lin in ls] for ls in layers], _transpose_gather, _transpose_scatter,
                  requires_grad)
    bias = Slot([[lin.bias for lin in ls] for ls in layers], _bias_gather, _bias_scatter, requires_grad)
    return weight, bias


def ensemble_slots(ensembles: Sequence[EnsembleMLP], requires_grad: bool = True) -> list[list[Slot]]:
    """``[weights, biases, gains, offsets]`` slot lists of ``K`` models' ``EnsembleMLP`` (``r = n_members``)."""
    groups = []
    for name in ("weights", "biases", "ln_gains", "ln_offsets"):
        n_layers = len(getattr(ensembles[0], name))
        groups.append([
            Slot([[getattr(e, name)[layer]] for e in ensembles], _same_gather, _same_scatter, requires_grad)
            for layer in range(n_layers)
        ])
    return groups


def vector_slot(tensors: Sequence[th.Tensor], requires_grad: bool = True) -> Slot:
    """``K`` models' parameter vectors (or scalars) as a ``(K, 1, d)`` slot (a state-independent ``log_std``,
    a temperature)."""
    return Slot([[t] for t in tensors], _row_gather, _row_scatter, requires_grad)


def per_member(x: th.Tensor, n: int) -> th.Tensor:
    """``(K, B, d) -> (K·n, B, d)``: each model's input repeated for its ``n`` ensemble members."""
    if n == 1:
        return x
    k = x.shape[0]
    return x.unsqueeze(1).expand(k, n, *x.shape[1:]).reshape(k * n, *x.shape[1:])


class StackedMLP:
    """``K`` models' copies of one MLP (``r`` members each), evaluated together by ``EnsembleMLP.forward``.

    :param template: an ``EnsembleMLP`` with the layers' activation, LayerNorm and precision (its own
        parameters are not used)
    :param weights: one slot per layer ``(K·r, in, out)``; ``biases`` ``(K·r, 1, out)``; ``gains`` /
        ``offsets`` the LayerNorm slots (empty without LayerNorm)
    :param rows: ``r``, members per model
    """

    def __init__(
        self,
        template: EnsembleMLP,
        weights: list[Slot],
        biases: list[Slot],
        gains: Sequence[Slot] = (),
        offsets: Sequence[Slot] = (),
        rows: int = 1,
    ) -> None:
        self.template = template
        self.weights, self.biases = list(weights), list(biases)
        self.gains, self.offsets = list(gains), list(offsets)
        self.rows = rows

    @property
    def slots(self) -> list[Slot]:
        return [*self.weights, *self.biases, *self.gains, *self.offsets]

    def params(self, detached: bool = False) -> tuple[list[th.Tensor], ...]:
        groups = (self.weights, self.biases, self.gains, self.offsets)
        return tuple([s.param.detach() if detached else s.param for s in g] for g in groups)

    def __call__(self, x: th.Tensor, detached: bool = False, exact_rows: int | None = None) -> th.Tensor:
        """:param x: ``(K, B, in)`` (each model's rows; repeated for its ``r`` members)
        :param detached: cut the parameters from the graph (gradients reach ``x`` only)
        :return: ``(K, r, B, out)``"""
        k = x.shape[0]
        out = self.template(per_member(x, self.rows), self.params(detached), exact_rows=exact_rows)
        return out.view(k, self.rows, *out.shape[1:])

    @classmethod
    def from_ensembles(cls, ensembles: Sequence[EnsembleMLP], requires_grad: bool = True) -> StackedMLP:
        weights, biases, gains, offsets = ensemble_slots(ensembles, requires_grad)
        return cls(ensembles[0], weights, biases, gains, offsets, rows=ensembles[0].n_members)

    @classmethod
    def from_linears(
        cls,
        layers: Sequence[Sequence[Sequence[nn.Linear]]],
        activation_fn: type[nn.Module],
        requires_grad: bool = True,
    ) -> StackedMLP:
        """From ``K`` models' layer lists (``layers[k][l]``: the linear layers of layer ``l``, side by side)."""
        pairs = [linear_slots([model[layer] for model in layers], requires_grad) for layer in range(len(layers[0]))]
        sizes = [pairs[0][0].param.shape[1], *(w.param.shape[2] for w, _ in pairs)]
        template = EnsembleMLP(1, sizes[0], sizes[-1], list(sizes[1:-1]), activation_fn)
        return cls(template, [w for w, _ in pairs], [b for _, b in pairs])


def linears_of(sequential: nn.Module) -> list[nn.Linear]:
    """The ``nn.Linear`` layers of an MLP in order (refusing any other module with parameters)."""
    out = []
    for module in sequential.modules():
        if isinstance(module, nn.Linear):
            out.append(module)
        elif module is not sequential and not isinstance(module, nn.Sequential) and any(
            True for _ in module.parameters(recurse=False)
        ):
            raise TypeError(f"cannot stack a {type(module).__name__} layer")
    return out


class StackedAdam:
    """Adam over stacked slots with one learning rate per model.

    It runs ``torch.optim.Adam``'s update (``amsgrad=False``, no weight decay) on the stacked tensors; its
    moments and step counts start from, and are given back to, the models' own optimizers, so that a model
    trained partly stacked and partly alone follows one optimizer trajectory.

    :param slots: the trained slots (``slot.param.grad`` set by a backward pass)
    :param optimizers: each model's optimizer holding the slots' sources
    """

    def __init__(self, slots: Sequence[Slot], optimizers: Sequence[th.optim.Optimizer]) -> None:
        self.slots = list(slots)
        self.optimizers = list(optimizers)
        groups = [opt.param_groups for opt in optimizers]
        if any(len(g) != 1 for g in groups):
            raise ValueError("a stacked optimizer needs one parameter group per model")
        g0 = groups[0][0]
        for g in groups:
            group = g[0]
            for key in ("betas", "eps", "weight_decay", "amsgrad", "maximize"):
                if group.get(key) != g0.get(key):
                    raise ValueError(f"the models' optimizers differ in {key}: they cannot be stacked")
        if g0.get("amsgrad") or g0.get("weight_decay") or g0.get("maximize"):
            raise ValueError("stacked Adam supports amsgrad=False, weight_decay=0, maximize=False only")
        if any(not isinstance(opt, th.optim.Adam) or isinstance(opt, th.optim.AdamW) for opt in optimizers):
            raise ValueError("stacked training supports the Adam optimizer only")
        for k_model, opt in enumerate(optimizers):
            held = {id(t) for s in self.slots for t in s.sources[k_model]}
            if held != {id(p) for p in opt.param_groups[0]["params"]}:
                raise ValueError("a stacked optimizer must hold exactly the parameters of each model's optimizer")
        self.beta1, self.beta2 = (float(b) for b in g0["betas"])
        self.eps = float(g0["eps"])
        k = len(optimizers)
        params = [s.param for s in self.slots]

        def state_of(opt: th.optim.Optimizer, key: str) -> Callable[[th.Tensor], th.Tensor | None]:
            return lambda t: opt.state.get(t, {}).get(key)

        self.exp_avg: list[th.Tensor] = []
        self.exp_avg_sq: list[th.Tensor] = []
        steps = []
        for k_model, opt in enumerate(optimizers):
            srcs = [t for s in self.slots for t in s.sources[k_model]]
            counts = {float(opt.state[t]["step"]) if t in opt.state else 0.0 for t in srcs}
            if len(counts) != 1:
                raise ValueError("a model's optimizer has taken different step counts for its parameters")
            steps.append(counts.pop())
        for slot in self.slots:
            moments = []
            for key in ("exp_avg", "exp_avg_sq"):
                blocks = []
                for k_model, opt in enumerate(optimizers):
                    values = [state_of(opt, key)(t) for t in slot.sources[k_model]]
                    if any(v is None for v in values):
                        values = [th.zeros_like(t) for t in slot.sources[k_model]]
                    blocks.append(slot.gather([v.detach() for v in values]))
                moments.append(th.cat(blocks).contiguous())
            self.exp_avg.append(moments[0])
            self.exp_avg_sq.append(moments[1])
        #: Adam steps taken per model
        # float64 on the parameters' device (a float64 scalar per model: exact step counts, cheap bias corrections)
        self.steps = th.tensor(steps, dtype=th.float64, device=params[0].device)
        self._params = params
        self._expand = [(s.rows, s.param.dim()) for s in self.slots]
        assert len(self.steps) == k

    def learning_rates(self) -> list[float]:
        """Each model's current learning rate (its optimizer's, as its schedule set it)."""
        return [float(opt.param_groups[0]["lr"]) for opt in self.optimizers]

    def zero_grad(self) -> None:
        for p in self._params:
            p.grad = None

    def step(self) -> None:
        """One Adam update of every model (``param.grad`` of each slot), each at its optimizer's learning rate."""
        params = [p for p in self._params if p.grad is not None]
        if len(params) != len(self._params):
            raise RuntimeError("a stacked parameter has no gradient")
        grads = [p.grad for p in params]
        self.steps += 1.0
        lr = th.tensor(self.learning_rates(), dtype=th.float64, device=self.steps.device)
        bias1 = 1.0 - self.beta1**self.steps
        bias2_sqrt = (1.0 - self.beta2**self.steps).sqrt()
        step_size = (lr / bias1).float()
        bias2_sqrt = bias2_sqrt.float()
        cache: dict[tuple[int, int], tuple[th.Tensor, th.Tensor]] = {}
        sizes, denoms = [], []
        for rows, ndim in self._expand:
            if (rows, ndim) not in cache:
                shape = (-1, *([1] * (ndim - 1)))
                cache[(rows, ndim)] = (
                    step_size.repeat_interleave(rows).view(shape),
                    bias2_sqrt.repeat_interleave(rows).view(shape),
                )
            s, d = cache[(rows, ndim)]
            sizes.append(s)
            denoms.append(d)
        with th.no_grad():
            th._foreach_lerp_(self.exp_avg, grads, 1.0 - self.beta1)
            th._foreach_mul_(self.exp_avg_sq, self.beta2)
            th._foreach_addcmul_(self.exp_avg_sq, grads, grads, 1.0 - self.beta2)
            denom = th._foreach_sqrt(self.exp_avg_sq)
            th._foreach_div_(denom, denoms)
            th._foreach_add_(denom, self.eps)
            update = th._foreach_div(self.exp_avg, denom)
            th._foreach_mul_(update, sizes)
            th._foreach_sub_(params, update)

    def write_back(self, models: Sequence[int] | None = None) -> None:
        """Give each model's optimizer its moments and step count (the parameters: :meth:`Slot.write_back`)."""
        with th.no_grad():
            for k in range(len(self.optimizers)) if models is None else models:
                opt = self.optimizers[k]
                for slot, m, v in zip(self.slots, self.exp_avg, self.exp_avg_sq, strict=True):
                    srcs = slot.sources[k]
                    for t, mk, vk in zip(srcs, slot.scatter(slot.block(k, m), srcs),
                                         slot.scatter(slot.block(k, v), srcs), strict=True):
                        state = opt.state[t]
                        if "exp_avg" not in state:
                            state["exp_avg"] = th.zeros_like(t, memory_format=th.preserve_format)
                            state["exp_avg_sq"] = th.zeros_like(t, memory_format=th.preserve_format)
                        state["exp_avg"].copy_(mk)
                        state["exp_avg_sq"].copy_(vk)
                        step = float(self.steps[k])
                        old = state.get("step")
                        state["step"] = (
                            th.tensor(step, dtype=old.dtype, device=old.device) if isinstance(old, th.Tensor)
                            else th.tensor(step, dtype=th.float32)
                        )
