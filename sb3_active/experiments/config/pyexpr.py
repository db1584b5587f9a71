"""The safe evaluator of rl-zoo's ``policy_kwargs`` strings: literals, ``dict(...)``, torch names; no eval."""

from __future__ import annotations

import ast
from typing import Any

__all__ = ["parse_policy_kwargs"]


def _activation_names() -> dict[str, Any]:
    from torch import nn

    names = ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU", "GELU", "Mish", "Sigmoid", "Identity", "Softplus")
    table: dict[str, Any] = {}
    for prefix in ("nn.", "th.nn.", "torch.nn."):
        for name in names:
            table[prefix + name] = getattr(nn, name)
    for prefix in ("th.optim.", "torch.optim.", "optim."):
        for name in ("Adam", "AdamW", "RMSprop", "SGD"):
            from torch import optim

            table[prefix + name] = getattr(optim, name)
    # the zoo's feature extractors and its TF-like RMSprop, by bare name as the zoo's files write them
    from stable_baselines3.common import torch_layers
    from stable_baselines3.common.sb2_compat.rmsprop_tf_like import RMSpropTFLike

    for name in ("FlattenExtractor", "CombinedExtractor", "NatureCNN"):
        table[name] = getattr(torch_layers, name)
        table[f"stable_baselines3.common.torch_layers.{name}"] = getattr(torch_layers, name)
    table["RMSpropTFLike"] = RMSpropTFLike
    return table


def _dotted(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        base = _dotted(node.value)
        return None if base is None else f"{base}.{node.attr}"
    return None


def parse_policy_kwargs(text: str) -> dict[str, Any]:
    """Evaluate an rl-zoo ``policy_kwargs`` string safely.

    Accepted: Python literals (numbers, strings, lists, tuples, dicts, ``True``/``False``/``None``),
    ``dict(key=value, ...)`` and names of torch activations / optimizers written as
    ``nn.ReLU``, ``th.nn.Tanh``, ``torch.optim.AdamW`` ... Anything else (other calls,
    attribute access, arithmetic beyond a unary minus) is refused.

    :param text: e.g. ``"dict(net_arch=[256, 256], activation_fn=nn.ReLU)"``
    :return: the keyword dict
    :raises ValueError: (or ``TypeError``) with the offending fragment
    """
    allowed_names = _activation_names()

    def convert(node: ast.AST) -> Any:
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.List):
            return [convert(e) for e in node.elts]
        if isinstance(node, ast.Tuple):
            return tuple(convert(e) for e in node.elts)
        if isinstance(node, ast.Dict):
            if any(k is None for k in node.keys):
                raise ValueError("'**' unpacking is not allowed")
            return {convert(k): convert(v) for k, v in zip(node.keys, node.values)}
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            value = convert(node.operand)
            if not isinstance(value, (int, float)):
                raise TypeError(f"unary sign on a non-number in '{ast.unparse(node)}'")
            return -value if isinstance(node.op, ast.USub) else value
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict":
            if node.args:
                raise ValueError("dict(...) takes keyword arguments only")
            return {kw.arg: convert(kw.value) for kw in node.keywords if kw.arg is not None}
        dotted = _dotted(node)
        if dotted is not None and dotted in allowed_names:
            return allowed_names[dotted]
        raise ValueError(
            f"'{ast.unparse(node)}' is not allowed (only literals, dict(...), "
            "nn.<Activation> / th.optim.<Optimizer> names, and the extractors FlattenExtractor, "
            "CombinedExtractor, NatureCNN)"
        )

    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ValueError(f"not a Python expression ({exc.msg})") from None
    value = convert(tree.body)
    if not isinstance(value, dict):
        raise TypeError(f"must evaluate to a dict, got {type(value).__name__}")
    return value
