"""Frozen dataclasses that are JAX pytrees: the model and the Poisson decoder pass through
``jit``, ``vmap`` and ``grad`` as arguments, their arrays as leaves.

equinox's ``Module`` does the same, but importing equinox is a noticeable part of a short
command's start-up (README, "The first fit in a new process"), which every ``springjax fit``
and ``import springjax.fitting`` would pay without using anything else of it.
:func:`pytree_class` is the part springjax needs:

- the fields marked :func:`static` (names, the template, settings, host-side factors) are
  the tree's auxiliary data, compared by value where they are plain values (strings,
  numbers, tuples of them) and by identity otherwise (a template, a dict of settings, a
  factor), so a static field never needs to be hashable itself;
- every other field is a child (an array, or any pytree);
- instances compare and hash by identity, as a function's closed-over object should, and
  print their arrays as ``f32[23,40140]`` instead of their values.
"""

import dataclasses
import reprlib
from typing import Any, TypeVar, dataclass_transform

import jax
import numpy as np

__all__ = ["pytree_class", "set_fields", "static"]

T = TypeVar("T", bound=type)

_PLAIN = (str, int, float, bool, complex, bytes, type(None))


def static(**kwargs: Any) -> Any:
    """A dataclass field kept out of the tree's leaves (its auxiliary data)."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def _plain(value: Any) -> bool:
    if isinstance(value, tuple):
        return all(_plain(v) for v in value)
    return isinstance(value, _PLAIN)


class _Static:
    """The static fields' values: equal when each is equal (plain values) or the same object."""

    __slots__ = ("values",)

    def __init__(self, values: tuple):
        self.values = values

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, _Static) or len(other.values) != len(self.values):
            return False
        return all(
            a is b or (_plain(a) and _plain(b) and a == b) for a, b in zip(self.values, other.values, strict=True)
        )

    def __hash__(self) -> int:
        return hash(tuple(v if _plain(v) else id(v) for v in self.values))


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, static))
def pytree_class(cls: T) -> T:
    """Make ``cls`` a frozen dataclass registered as a JAX pytree (see the module docstring).

    A class body's own ``__init__`` is kept (dataclasses do not replace it); it sets its
    fields with :func:`set_fields`, as the instance is frozen.

    >>> @pytree_class
    ... class Pair:
    ...     a: jax.Array
    ...     name: str = static()
    >>> leaves, tree = jax.tree_util.tree_flatten(Pair(np.zeros(2), "x"))
    >>> len(leaves), jax.tree_util.tree_unflatten(tree, [np.ones(2)]).name
    (1, 'x')
    """
    dataclasses.dataclass(frozen=True, eq=False, repr=False)(cls)  # adds the methods to cls itself
    fields = dataclasses.fields(cls)
    children = tuple(f.name for f in fields if not f.metadata.get("static"))
    statics = tuple(f.name for f in fields if f.metadata.get("static"))
    keys = tuple(jax.tree_util.GetAttrKey(n) for n in children)

    def flatten(obj):
        return [getattr(obj, n) for n in children], _Static(tuple(getattr(obj, n) for n in statics))

    def flatten_with_keys(obj):
        leaves, aux = flatten(obj)
        return list(zip(keys, leaves, strict=True)), aux

    def unflatten(aux: _Static, leaves) -> Any:
        obj: Any = object.__new__(cls)
        set_fields(obj, **dict(zip(children, leaves, strict=True)), **dict(zip(statics, aux.values, strict=True)))
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    cls.__repr__ = _repr  # type: ignore[assignment]
    return cls


def set_fields(obj: Any, **values: Any) -> None:
    """Set fields of a frozen :func:`pytree_class` instance (in its ``__init__``)."""
    for name, value in values.items():
        object.__setattr__(obj, name, value)


def _short(value: Any) -> str:
    if isinstance(value, (jax.Array, np.ndarray)):
        kind = {"f": "f", "i": "i", "u": "u", "b": "bool"}.get(value.dtype.kind, str(value.dtype))
        bits = "" if kind == "bool" else str(8 * value.dtype.itemsize)
        return f"{kind}{bits}[{','.join(map(str, value.shape))}]"
    return reprlib.repr(value)


def _repr(self: Any) -> str:
    body = ", ".join(f"{f.name}={_short(getattr(self, f.name, None))}" for f in dataclasses.fields(self))
    return f"{type(self).__name__}({body})"
