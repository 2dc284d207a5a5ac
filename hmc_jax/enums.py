"""Status enumerations that survive ``jit`` as data.

A status inside a jitted, vmapped program is an integer array (one code per element of
the batch, never a Python branch); on the host the same code has a name (the string
written to tables) and a message (what it means, for reports). :class:`Enumeration`
holds the three in one place per layer, in the spirit of ``equinox.Enumeration`` /
``optimistix.RESULTS``: ``E.NAME`` is the integer code to use in array code,
``E.name(code)`` / ``E.names(codes)`` the strings, ``E.message(code)`` the meaning.
:class:`Flags` is the bit-flag variant (statuses that combine with ``|``).
"""
from __future__ import annotations

import numpy as np


class _Named:
    """Members given as ``name=message`` keyword arguments, in order; ``_value(j)`` is the
    code of member j, set as the attribute ``NAME``."""

    def __init__(self, title: str, **members: str):
        self.title = title
        self._names = tuple(members)
        self._messages = tuple(members.values())
        for j, name in enumerate(self._names):
            setattr(self, name.upper(), self._value(j))

    @staticmethod
    def _value(j: int) -> int:
        raise NotImplementedError


class Enumeration(_Named):
    """Named integer codes 0, 1, …, with a message each. ``E.OK`` → 0 and so on."""

    @staticmethod
    def _value(j: int) -> int:
        return j

    def __len__(self) -> int:
        return len(self._names)

    def __iter__(self):
        return iter(self._names)

    def __getitem__(self, code) -> str:
        return self.name(code)

    def __contains__(self, name) -> bool:
        return name in self._names

    def code(self, name: str) -> int:
        """The code of ``name`` (ValueError naming the allowed ones otherwise)."""
        try:
            return self._names.index(name)
        except ValueError:
            raise ValueError(f"{self.title} status {name!r}: must be one of "
                             f"{', '.join(self._names)}") from None

    def name(self, code) -> str:
        return self._names[int(code)]

    def names(self, codes) -> np.ndarray:
        """Names of an array of codes (host side), same shape."""
        return np.asarray(self._names, dtype=object)[np.asarray(codes, dtype=int)]

    def message(self, code_or_name) -> str:
        c = code_or_name if not isinstance(code_or_name, str) else self.code(code_or_name)
        return self._messages[int(c)]

    def items(self):
        """(name, message) pairs in code order."""
        return list(zip(self._names, self._messages))


class Flags(_Named):
    """Named bit flags combined with ``|``; 0 means none is set. ``F.NAME`` → its bit."""

    @staticmethod
    def _value(j: int) -> int:
        return 1 << j
    def names(self, value) -> tuple[str, ...]:
        """Names of the flags set in ``value`` (host side)."""
        v = int(value)
        return tuple(n for j, n in enumerate(self._names) if v & (1 << j))

    def message(self, value) -> str:
        set_ = [m for j, m in enumerate(self._messages) if int(value) & (1 << j)]
        return "; ".join(set_) if set_ else "clean"

    def items(self):
        return [(n, 1 << j, m) for j, (n, m) in enumerate(zip(self._names, self._messages))]
