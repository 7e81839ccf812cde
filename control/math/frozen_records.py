"""A cheaper ``__init__`` for the frozen dataclasses built on every control tick.

A frozen dataclass's generated ``__init__`` stores each field through ``object.__setattr__`` (its
own ``__setattr__`` refuses): 14 µs for a 15-field record against 2.5 µs for one ``__dict__``
update (measured on the 2-core CI machine, Python 3.11), and the pipeline builds several such
records per drone per tick (the tick's output, the health sample, the SMC's output, the attitude
command, the references). :func:`fast_init` replaces the generated ``__init__`` with one that fills
the instance's ``__dict__`` in one update and then runs ``__post_init__`` if the class has one:
the same signature, defaults, values and checks; the instance stays frozen (assignment still
raises ``FrozenInstanceError``), and equality, hashing, ``repr``, ``dataclasses.replace`` and
pickling are the dataclass's own.

Pure: standard library only.
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar

T = TypeVar("T")


def fast_init(cls: type[T]) -> type[T]:
    """Give the frozen dataclass ``cls`` the one-update ``__init__`` (module docstring). Only for
    plain fields (no ``default_factory``, ``init=False``, keyword-only fields or ``__slots__``):
    TypeError otherwise, at import."""
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen:
        raise TypeError(f"fast_init: {cls.__name__} is not a frozen dataclass")
    if "__slots__" in cls.__dict__:
        raise TypeError(f"fast_init: {cls.__name__} has __slots__ (no instance __dict__ to fill)")
    fields = dataclasses.fields(cls)
    namespace: dict[str, object] = {}
    signature = []
    for f in fields:
        if not f.init or f.kw_only or f.default_factory is not dataclasses.MISSING:
            raise TypeError(f"fast_init: {cls.__name__}.{f.name} is not a plain field")
        if f.default is dataclasses.MISSING:
            signature.append(f.name)
        else:
            namespace[f"_default_{f.name}"] = f.default
            signature.append(f"{f.name}=_default_{f.name}")
    names = [f.name for f in fields]
    body = f"    self.__dict__.update({', '.join(f'{n}={n}' for n in names)})\n"
    if hasattr(cls, "__post_init__"):
        body += "    self.__post_init__()\n"
    source = f"def __init__(self, {', '.join(signature)}):\n{body}"
    exec(source, namespace)       # generated from the class's own field names
    init = namespace["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"   # type: ignore[attr-defined]
    init.__doc__ = cls.__init__.__doc__                  # type: ignore[misc]
    cls.__init__ = init                                  # type: ignore[misc]
    return cls
