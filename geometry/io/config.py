"""Constructor arguments captured once, as diffusers' ``register_to_config`` does.

A class that derives from :class:`ConfigMixin` gets ``self.config``: the arguments its
``__init__`` was called with, bound to the signature with defaults applied (``**kwargs`` are
flattened in), set *before* the constructor body runs. A constructor that resolves a default
(say ``time_sampler=None`` to a concrete sampler) may write the resolved value back into
``self.config`` so that a saved model rebuilds exactly. ``type(self)(**self.config)`` rebuilds it.

:func:`encode_config` turns such a dict into JSON: plain values as they are, tuples as lists,
objects with a ``to_config()`` method as that dict, and module classes
(``norm_layer=nn.LayerNorm``) as ``{"__class__": "module:Name"}``. Anything else raises, naming
the argument.

Trust model: a ``config.json`` is data. :func:`decode_config` turns a ``{"__class__": ...}``
value back into a class only when it names an ``nn.Module`` subclass *defined* in ``torch.nn``
or in this library's packages (``aml``, ``g3t``, ``fusion``, ``geometry``; matched on dotted
module boundaries), by its plain name in the module that defines it: no attribute traversal, no
re-exported names, nothing imported from anywhere else, no functions. ``examples`` (application
code) is not trusted.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import math
import sys
from typing import Any

__all__ = ["ANY", "ConfigMixin", "decode_config", "encode_config", "retire_options"]

#: Packages whose module classes a config may name (and :func:`decode_config` may import).
TRUSTED_PACKAGES = ("torch.nn", "aml", "g3t", "fusion", "geometry")


def _trusted_module(module: str) -> bool:
    parts = module.split(".")
    if not module or not all(p.isidentifier() for p in parts):
        return False
    return any(module == p or module.startswith(p + ".") for p in TRUSTED_PACKAGES)


def _module_class(value: type) -> bool:
    from torch import nn  # the library's packages import torch anyway; config.py itself need not

    return issubclass(value, nn.Module)


def _bind(signature: inspect.Signature, args: tuple, kwargs: dict) -> dict[str, Any]:
    bound = signature.bind(None, *args, **kwargs)  # None stands for self
    bound.apply_defaults()
    config: dict[str, Any] = {}
    for i, (name, value) in enumerate(bound.arguments.items()):
        kind = signature.parameters[name].kind
        if i == 0:
            continue  # self
        if kind is inspect.Parameter.VAR_KEYWORD:
            config.update(value)
        elif kind is inspect.Parameter.VAR_POSITIONAL:
            if value:
                raise TypeError(f"ConfigMixin cannot record *{name} arguments; got {value}")
        else:
            config[name] = value
    return config


class ConfigMixin:
    """Records the constructor's arguments in ``self.config`` (see the module docstring)."""

    config: dict[str, Any]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is None:
            return  # inherits a wrapped __init__
        signature = inspect.signature(init)

        @functools.wraps(init)
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            if type(self).__init__ is __init__:  # the most derived constructor records
                object.__setattr__(self, "config", _bind(signature, args, kwargs))
            init(self, *args, **kwargs)

        cls.__init__ = __init__


def _encode(name: str, value: Any) -> Any:
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int | float):
        if isinstance(value, float) and not math.isfinite(value):
            raise TypeError(f"config argument {name!r} must be finite to be saved; got {value}")
        return value
    if hasattr(value, "item") and getattr(value, "ndim", None) == 0:  # numpy / torch scalars
        return _encode(name, value.item())
    if isinstance(value, list | tuple):
        return [_encode(f"{name}[{i}]", v) for i, v in enumerate(value)]
    if isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            raise TypeError(f"config argument {name!r} must have string keys to be saved")
        return {k: _encode(f"{name}.{k}", v) for k, v in value.items()}
    if isinstance(value, type):
        path = f"{value.__module__}:{value.__qualname__}"
        if (
            not _trusted_module(value.__module__)
            or not value.__qualname__.isidentifier()
            or not _module_class(value)
        ):
            raise TypeError(
                f"config argument {name!r} = {path} cannot be saved: only nn.Module classes "
                f"defined at the top level of {', '.join(TRUSTED_PACKAGES)} are recorded by name"
            )
        return {"__class__": path}
    if callable(getattr(value, "to_config", None)):
        return _encode(name, value.to_config())
    raise TypeError(
        f"config argument {name!r} = {value!r} ({type(value).__name__}) cannot be saved as JSON; "
        "pass a plain value, a class of torch.nn, or an object with to_config()"
    )


def encode_config(config: dict[str, Any]) -> dict[str, Any]:
    """A JSON-able copy of ``config``; raises ``TypeError`` naming an argument that is not."""
    return {k: _encode(k, v) for k, v in config.items()}


def _resolve_class(path: Any) -> type:
    """The class that ``{"__class__": path}`` names, under the trust model above."""
    if not isinstance(path, str):
        raise ValueError(f"a '__class__' value must be a 'module:Name' string; got {path!r}")
    module, sep, name = path.partition(":")
    if not sep or not name.isidentifier():
        raise ValueError(f"config names {path!r}; a class is named 'module:Name'")
    if not _trusted_module(module):
        raise ValueError(
            f"config names a class outside {', '.join(TRUSTED_PACKAGES)}: {path!r} "
            "(a config may name only this library's and torch.nn's module classes)"
        )
    try:
        namespace = vars(sys.modules.get(module) or importlib.import_module(module))
    except ImportError as err:
        raise ValueError(f"config names a class that does not exist: {path}") from err
    obj = namespace.get(name)
    if obj is None:
        raise ValueError(f"config names a class that does not exist: {path}")
    if (
        not isinstance(obj, type)
        or obj.__module__ != module
        or obj.__qualname__ != name
        or not _module_class(obj)
    ):
        raise ValueError(
            f"config names {path!r}, which is not an nn.Module class defined in {module}"
        )
    return obj


def _decode(value: Any) -> Any:
    if isinstance(value, list):
        return [_decode(v) for v in value]
    if isinstance(value, dict):
        if "__class__" in value:
            if set(value) != {"__class__"}:
                raise ValueError(f"a '__class__' value has no other keys; got {sorted(value)}")
            return _resolve_class(value["__class__"])
        return {k: _decode(v) for k, v in value.items()}
    return value


def decode_config(config: dict[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`encode_config` (lists stay lists; constructors accept them).

    Raises:
        ValueError: a ``__class__`` value that the trust model (module docstring) refuses.
    """
    return {k: _decode(v) for k, v in config.items()}


ANY = object()
"""A retired option whose saved value does not matter (a runtime switch such as ``fused_attn``)."""


def retire_options(
    config: dict[str, Any], retired: dict[str, Any], *, owner: str, where: str
) -> dict[str, Any]:
    """Drop the options a class no longer takes from a saved ``config``.

    An old checkpoint loads when each retired option holds the one behaviour that remains
    (``retired[name]``, or :data:`ANY`); otherwise a ``ValueError`` names the option, because
    the saved weights were trained for a behaviour this version cannot rebuild.
    """
    config = dict(config)
    for name, kept in retired.items():
        if name not in config:
            continue
        value = config.pop(name)
        if kept is not ANY and value != kept:
            raise ValueError(
                f"{where} was saved with {name}={value!r}; {owner} no longer supports it "
                f"(only {name}={kept!r} remains), so these weights cannot be rebuilt"
            )
    return config
