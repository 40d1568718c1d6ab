"""numpy RNG states as plain python values, so that they load with ``weights_only=True``.

numpy RNG states hold numpy arrays (the MT19937 key) and numpy scalars, which the weights-only
unpickler of ``torch.load`` refuses. [`to_plain`][mspp_torchrl.rng.to_plain] stores every array
as ``{"ndarray": nested python ints/floats, "dtype": ..., "shape": ...}`` and every numpy scalar
as a python number: python ints are exact at any width, so the round trip through
[`from_plain`][mspp_torchrl.rng.from_plain] is bit-exact for every numpy bit generator's state
(uint32 and uint64 arrays alike). This is the format of the env RNG states of
[`mspp_torchrl.envs`][mspp_torchrl.envs] and of numpy's global state in
[`mspp_torchrl.checkpoint`][mspp_torchrl.checkpoint]; it imports nothing of the package.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["from_plain", "to_plain"]

_NDARRAY = "ndarray"


def to_plain(obj: Any) -> Any:
    """A numpy RNG state with its arrays and numpy scalars as plain python values.

    Dicts, lists and tuples are rebuilt with the same type; other values pass through.

    Examples:
        >>> import numpy as np
        >>> state = np.random.RandomState(0).get_state()
        >>> plain = to_plain(state)
        >>> plain[0], sorted(plain[1]), plain[1]["dtype"], plain[1]["shape"]
        ('MT19937', ['dtype', 'ndarray', 'shape'], '<u4', [624])
        >>> type(plain[2])
        <class 'int'>
    """
    if isinstance(obj, np.ndarray):
        return {_NDARRAY: obj.tolist(), "dtype": obj.dtype.str, "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {key: to_plain(value) for key, value in obj.items()}
    if isinstance(obj, (tuple, list)):
        return type(obj)(to_plain(value) for value in obj)
    return obj


def from_plain(obj: Any) -> Any:
    """Inverse of [`to_plain`][mspp_torchrl.rng.to_plain]; states already holding numpy
    arrays (of older in-memory callers) pass through unchanged.

    Examples:
        >>> import numpy as np
        >>> rs = np.random.RandomState(0)
        >>> state = from_plain(to_plain(rs.get_state()))
        >>> a = rs.rand()
        >>> rs.set_state(state)
        >>> rs.rand() == a
        True
    """
    if isinstance(obj, dict):
        if set(obj) == {_NDARRAY, "dtype", "shape"}:
            return np.array(obj[_NDARRAY], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"])
        return {key: from_plain(value) for key, value in obj.items()}
    if isinstance(obj, (tuple, list)):
        return type(obj)(from_plain(value) for value in obj)
    return obj
