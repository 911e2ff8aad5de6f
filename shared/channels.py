"""The channel layout and the state codec (the paper's section II.C.1, Table I).

A World declares named groups of binary sensor channels. A *state* is the set of
its active channels, held as a sorted ``uint16``/``uint32`` array of channel indices
(the sparse form). The packed form is ``numpy.packbits`` of the dense 0/1 vector
(big-endian bit order within a byte, ``ceil(n / 8)`` bytes); it is what the similarity
index and the brute-force scan work on. On the wire a state is bytes, tagged with its
form, never a list of Python ints.
"""

from __future__ import annotations

import functools
from collections import abc
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

SPARSE = "sparse"
PACKED = "packed"


@dataclass(frozen=True)
class ChannelGroup:
    """One sensor modality of Table I: a name, a number of channels and where they start."""

    name: str
    size: int
    offset: int

    @property
    def stop(self) -> int:
        return self.offset + self.size


class ChannelLayout:
    """The named channel groups of a World, in order (Table I for the arm world)."""

    def __init__(self, groups: Iterable[tuple[str, int]]):
        self.groups: list[ChannelGroup] = []
        offset = 0
        for name, size in groups:
            if size <= 0:
                raise ValueError(f"channel group {name!r} needs a positive size, got {size}")
            if any(g.name == name for g in self.groups):
                raise ValueError(f"duplicate channel group {name!r}")
            self.groups.append(ChannelGroup(name, int(size), offset))
            offset += int(size)
        self.size = offset
        self.n_bytes = (offset + 7) // 8
        self.tail_mask = (1 << (8 * self.n_bytes - offset)) - 1
        """The bits of a packed state's last byte past the last channel: never set."""
        self.dtype = np.uint16 if offset <= np.iinfo(np.uint16).max + 1 else np.uint32
        self._by_name = {g.name: g for g in self.groups}

    def __getitem__(self, name: str) -> ChannelGroup:
        return self._by_name[name]

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ChannelLayout) and self.to_list() == other.to_list()

    def __repr__(self) -> str:
        inner = ", ".join(f"{g.name}={g.size}" for g in self.groups)
        return f"ChannelLayout({inner}; total={self.size})"

    def offset(self, name: str) -> int:
        return self._by_name[name].offset

    def slice(self, name: str) -> slice:
        g = self._by_name[name]
        return slice(g.offset, g.stop)

    def to_list(self) -> list[list]:
        """The layout as ``[[name, size, offset], ...]``, the form the protocol exports."""
        return [[g.name, g.size, g.offset] for g in self.groups]

    @classmethod
    def from_list(cls, rows: Sequence[Sequence]) -> "ChannelLayout":
        layout = cls((str(r[0]), int(r[1])) for r in rows)
        for g, r in zip(layout.groups, rows):
            if len(r) > 2 and int(r[2]) != g.offset:
                raise ValueError(f"group {g.name!r}: offset {r[2]} does not follow the sizes")
        return layout

    # -- the codec ---------------------------------------------------------------

    def sparse(self, indices: Iterable[int] | np.ndarray) -> np.ndarray:
        """A validated state: sorted, unique channel indices inside the layout."""
        arr = np.unique(np.asarray(indices, dtype=np.int64))
        if arr.size and (arr[0] < 0 or arr[-1] >= self.size):
            raise ValueError(f"channel index outside [0, {self.size})")
        return arr.astype(self.dtype)

    def from_dense(self, dense: np.ndarray) -> np.ndarray:
        dense = np.asarray(dense)
        if dense.shape != (self.size,):
            raise ValueError(f"dense state must have shape ({self.size},), got {dense.shape}")
        return np.flatnonzero(dense != 0).astype(self.dtype)  # a bool array: numpy finds those fastest

    def pack(self, state: np.ndarray) -> np.ndarray:
        return pack(state, self.size)

    def unpack(self, packed: np.ndarray) -> np.ndarray:
        return unpack(packed, self.size).astype(self.dtype)

    def encode(self, state: np.ndarray, form: str | None = None) -> tuple[str, bytes]:
        """``(form, bytes)`` for the wire; by default the smaller of the two forms."""
        sparse_len = len(state) * np.dtype(self.dtype).itemsize
        if form is None:
            form = SPARSE if sparse_len < self.n_bytes else PACKED
        if form == SPARSE:
            return SPARSE, np.asarray(state).astype(np.dtype(self.dtype).newbyteorder("<")).tobytes()
        if form == PACKED:
            return PACKED, self.pack(state).tobytes()
        raise ValueError(f"unknown state form {form!r}")

    def encode_dense(self, dense: np.ndarray) -> tuple[str, bytes]:
        """``encode(from_dense(dense))``, the same bytes, without the sparse form in between
        when the packed one is smaller (a World's observation, on the hot path)."""
        dense = np.asarray(dense)
        if dense.shape != (self.size,):
            raise ValueError(f"dense state must have shape ({self.size},), got {dense.shape}")
        active = dense != 0
        if np.count_nonzero(active) * np.dtype(self.dtype).itemsize < self.n_bytes:
            return self.encode(np.flatnonzero(active).astype(self.dtype), SPARSE)
        return PACKED, np.packbits(active).tobytes()

    def decode(self, form: str, data: bytes) -> np.ndarray:
        """The inverse of :meth:`encode`; raises ``ValueError`` on anything malformed."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise ValueError("state data must be bytes")
        if form == PACKED:
            if len(data) != self.n_bytes:
                raise ValueError(f"packed state must be {self.n_bytes} bytes, got {len(data)}")
            packed = np.frombuffer(data, dtype=np.uint8)
            if packed[-1] & self.tail_mask:
                raise ValueError("packed state has bits set past the last channel")
            return self.unpack(packed)
        if form == SPARSE:
            itemsize = np.dtype(self.dtype).itemsize
            if len(data) % itemsize:
                raise ValueError(f"sparse state length must be a multiple of {itemsize}")
            arr = np.frombuffer(data, dtype=np.dtype(self.dtype).newbyteorder("<")).astype(self.dtype)
            if arr.size > self.size:
                raise ValueError("sparse state has more indices than channels")
            if arr.size and (np.any(np.diff(arr.astype(np.int64)) <= 0) or int(arr[-1]) >= self.size):
                raise ValueError("sparse state must be strictly increasing channel indices inside the layout")
            return arr
        raise ValueError(f"unknown state form {form!r}")

    def _decode_at(self, i: int, form: str, data: bytes) -> np.ndarray:
        try:
            return self.decode(form, data)
        except ValueError as e:
            raise ValueError(f"[{i}]: {e}") from None

    def describe(self, state: np.ndarray) -> dict[str, list[int]]:
        """Active channels per group, relative to each group's offset (for people and tools)."""
        out: dict[str, list[int]] = {}
        for g in self.groups:
            lo, hi = np.searchsorted(state, [g.offset, g.stop])
            out[g.name] = [int(c) - g.offset for c in state[lo:hi]]
        return out


def pack(state: np.ndarray, n_channels: int) -> np.ndarray:
    """Packed bits of a sparse state (``ceil(n / 8)`` bytes, big-endian bits)."""
    dense = np.zeros(n_channels, dtype=np.uint8)
    dense[np.asarray(state, dtype=np.int64)] = 1
    return np.packbits(dense)


def unpack(packed: np.ndarray, n_channels: int) -> np.ndarray:
    """Sorted active channel indices of a packed state (a Planner's every state: numba's
    kernel when it is there, 3 us against numpy's 12-20 for the arm's 4,141 channels)."""
    packed = np.asarray(packed, dtype=np.uint8)
    nb = _kernels()
    if nb is not None:
        out = np.empty(n_channels, dtype=np.int64)
        return out[: int(nb.unpack_states(packed.reshape(1, -1), n_channels, out)[0])]
    bits = np.unpackbits(packed, count=n_channels)
    return np.flatnonzero(bits.view(bool))  # 0/1 bytes as bools: numpy finds those fastest


@functools.cache
def _kernels():
    """shared.index_numba, or None without numba (looked up once)."""
    from slearn.shared.index import _numba_kernels

    return _numba_kernels("auto")


class WireStates(abc.Sequence):
    """The states of one message, each checked as :meth:`ChannelLayout.decode` checks it and
    the packed ones unpacked together on the first read (the Engine reads only the last state of
    most episodes, and that one's goal flag straight from its packed bits)."""

    def __init__(self, layout: ChannelLayout, forms: Sequence[str], datas: Sequence[bytes]):
        self.layout = layout
        self._forms, self._datas = list(forms), list(datas)
        n, width = len(forms), layout.n_bytes
        self._items: list = [None] * n
        if self._forms.count(PACKED) == n:  # an arm World's states: all packed, checked together
            self._packed, self._row_of, packed_datas = range(n), None, self._datas
        else:
            self._packed = [i for i, f in enumerate(forms) if f == PACKED]
            self._row_of = dict(zip(self._packed, range(len(self._packed))))
            packed_datas = [datas[i] for i in self._packed]
        if packed_datas and not (min(map(len, packed_datas)) == max(map(len, packed_datas)) == width
                                 and all(type(d) is bytes for d in packed_datas)):
            for i in self._packed:
                if not isinstance(datas[i], bytes) or len(datas[i]) != width:
                    layout._decode_at(i, forms[i], datas[i])  # raises, naming it
        self.rows = np.frombuffer(b"".join(packed_datas), dtype=np.uint8).reshape(len(self._packed), width)
        stray = np.flatnonzero(self.rows[:, -1] & layout.tail_mask) if len(self._packed) else ()
        if len(stray):
            bad = self._packed[int(stray[0])]
            layout._decode_at(bad, forms[bad], datas[bad])
        if len(self._packed) < n:
            for i, f in enumerate(forms):
                if f != PACKED:
                    self._items[i] = layout._decode_at(i, f, datas[i])
        self._unpacked = not self._packed

    @classmethod
    def packed(cls, layout: ChannelLayout, rows: np.ndarray, datas: list[bytes] | None = None) -> WireStates:
        """States that all came packed and are already checked: ``rows`` their bytes as a
        ``(len, n_bytes)`` array, ``datas`` the states' bytes as they came (None: they came as
        one block, the rows' bytes; a batch's episodes are checked together,
        :func:`slearn.shared.schemas.decode_episodes`)."""
        ws = object.__new__(cls)
        n = len(rows)
        ws.layout, ws._forms, ws._datas, ws.rows = layout, [PACKED] * n, datas, rows
        ws._items, ws._packed, ws._row_of, ws._unpacked = [None] * n, range(n), None, not n
        return ws

    @classmethod
    def block(cls, layout: ChannelLayout, data: bytes) -> WireStates:
        """States that came as one block of packed rows (``len(data)`` a multiple of
        ``layout.n_bytes``), each checked as :meth:`ChannelLayout.decode` checks it."""
        rows = np.frombuffer(data, dtype=np.uint8).reshape(-1, layout.n_bytes)
        stray = np.flatnonzero(rows[:, -1] & layout.tail_mask)
        if len(stray):
            bad = int(stray[0])
            layout._decode_at(bad, PACKED, rows[bad].tobytes())  # raises, naming it
        return cls.packed(layout, rows)

    def packed_row(self, i: int) -> np.ndarray | None:
        """State ``i`` as its packed bits (one row of ``ceil(size / 8)`` bytes), None if it came sparse."""
        i = range(len(self))[i]
        k = i if self._row_of is None else self._row_of.get(i)
        return None if k is None else self.rows[k]

    def wire(self) -> list[tuple[str, bytes]]:
        """Each state as it came: (form, bytes), the same that :meth:`ChannelLayout.encode` gives
        or the other form of the same state (the library's changes re-use them)."""
        if self._datas is None:  # they came as one block
            self._datas = [r.tobytes() for r in self.rows]
        return list(zip(self._forms, self._datas))

    def packed_rows(self) -> np.ndarray | None:
        """Every state as its packed bits, ``(len, ceil(size / 8))`` uint8; None unless all came packed."""
        return self.rows if len(self._packed) == len(self) else None

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, i):
        if isinstance(i, slice):  # a trail of the episode: still the wire's states
            return self._part(i)
        if not self._unpacked:
            for k, state in zip(self._packed, unpack_rows(self.rows, self.layout.size, self.layout.dtype)):
                self._items[k] = state
            self._unpacked = True
        return self._items[i]

    def _part(self, sl: slice) -> WireStates:
        part = object.__new__(WireStates)
        part.layout = self.layout
        part._forms, part._items = self._forms[sl], self._items[sl]
        part._datas = None if self._datas is None else self._datas[sl]
        if self._row_of is None:  # all packed: the rows are the states
            part._packed, part._row_of, part.rows = range(len(part._items)), None, self.rows[sl]
        else:
            picked = range(len(self))[sl]
            part._packed = [k for k, i in enumerate(picked) if i in self._row_of]
            part._row_of = {k: j for j, k in enumerate(part._packed)}
            part.rows = self.rows[[self._row_of[i] for i in picked if i in self._row_of]]
        part._unpacked = self._unpacked or not part._packed
        return part


def unpack_rows(rows: np.ndarray, n_channels: int, dtype) -> list[np.ndarray]:
    """``[unpack(r, n_channels) for r in rows]`` as ``dtype``, in one pass (numba's when it is there)."""
    nb = _kernels()
    if nb is not None:
        out = np.empty(rows.shape[0] * n_channels, dtype=np.int64)
        ends = nb.unpack_states(rows, n_channels, out).tolist()
        flat = out[: ends[-1]].astype(dtype)
        return [flat[a:b] for a, b in zip([0, *ends[:-1]], ends)]
    flat = np.flatnonzero(np.unpackbits(rows, axis=1, count=n_channels).view(bool))  # 1-D: numpy's fastest
    cuts = np.searchsorted(flat, np.arange(1, len(rows)) * n_channels)
    starts = np.repeat(np.arange(len(rows)) * n_channels, np.diff(cuts, prepend=0, append=len(flat)))
    return np.split((flat - starts).astype(dtype), cuts)


def arm_layout() -> ChannelLayout:
    """Table I of the paper: the arm world's 4141 channels."""
    return ChannelLayout(
        [
            ("vision", 2500),
            ("joint1", 600),
            ("joint2", 300),
            ("joint3", 200),
            ("joint4", 200),
            ("joint5", 200),
            ("joint6", 100),
            ("joint7", 40),
            ("goal", 1),
        ]
    )
