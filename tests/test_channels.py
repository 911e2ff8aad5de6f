"""Channel layout and state codec (Table I; states as bytes)."""

import numpy as np
import pytest

from slearn.shared import channels
from slearn.shared.channels import PACKED, SPARSE, ChannelLayout, arm_layout, pack


def test_arm_layout_is_table_one():
    L = arm_layout()
    assert [g.size for g in L.groups] == [2500, 600, 300, 200, 200, 200, 100, 40, 1]
    assert L.size == 4141 and L.n_bytes == 518
    assert L.offset("goal") == 4140 and L.slice("joint1") == slice(2500, 3100)
    assert ChannelLayout.from_list(L.to_list()) == L


@pytest.mark.parametrize("form", [SPARSE, PACKED, None])
def test_codec_round_trip(form):
    L = arm_layout()
    rng = np.random.default_rng(0)
    for n in (0, 1, 7, 300, 4141):
        state = L.sparse(rng.choice(L.size, n, replace=False))
        f, data = L.encode(state, form)
        assert isinstance(data, bytes)
        back = L.decode(f, data)
        assert back.dtype == L.dtype and np.array_equal(back, state)
        assert np.array_equal(L.unpack(L.pack(state)), state)
        dense = np.zeros(L.size, np.int8)
        dense[state] = 1
        assert np.array_equal(L.from_dense(dense), state)


@pytest.mark.parametrize("n_channels", [1, 7, 8, 9, 4141])
def test_one_state_unpacks_the_same_with_numba_and_without(n_channels, monkeypatch):
    rng = np.random.default_rng(n_channels)
    states = [np.sort(rng.choice(n_channels, k, replace=False)) for k in {0, 1, n_channels // 2, n_channels}]
    with_numba = [channels.unpack(pack(s, n_channels), n_channels) for s in states]
    monkeypatch.setattr(channels, "_kernels", lambda: None)
    without = [channels.unpack(pack(s, n_channels), n_channels) for s in states]
    for s, a, b in zip(states, with_numba, without):
        assert np.array_equal(a, s) and np.array_equal(b, s)


def test_encode_picks_the_smaller_form():
    L = arm_layout()
    assert L.encode(L.sparse([1, 2, 3]))[0] == SPARSE
    assert L.encode(L.sparse(range(0, 4141, 3)))[0] == PACKED


@pytest.mark.parametrize(
    "form,data",
    [
        (PACKED, b"\x00" * 517),  # short
        (PACKED, b"\x00" * 517 + b"\x01"),  # a bit past channel 4140
        (SPARSE, b"\x01"),  # odd length
        (SPARSE, np.array([5, 3], "<u2").tobytes()),  # not increasing
        (SPARSE, np.array([5, 5], "<u2").tobytes()),  # duplicate
        (SPARSE, np.array([4141], "<u2").tobytes()),  # outside
        ("dense", b""),
    ],
)
def test_decode_rejects_malformed(form, data):
    with pytest.raises(ValueError):
        arm_layout().decode(form, data)


@pytest.mark.parametrize("dtype", [np.int8, np.uint8, np.float32, bool])
def test_encoding_a_dense_observation_gives_the_bytes_of_its_sparse_state(dtype):
    rng = np.random.default_rng(3)
    for layout in (arm_layout(), ChannelLayout([("a", 13), ("b", 300)])):
        for density in (0.0, 0.01, 0.06, 0.2, 1.0):
            dense = (rng.random(layout.size) < density).astype(dtype)
            assert layout.encode_dense(dense) == layout.encode(layout.from_dense(dense))
    with pytest.raises(ValueError, match="shape"):
        arm_layout().encode_dense(np.zeros(10))


def test_describe_and_bad_layouts():
    L = ChannelLayout([("a", 3), ("b", 2)])
    assert L.describe(L.sparse([0, 2, 4])) == {"a": [0, 2], "b": [1]}
    with pytest.raises(ValueError):
        ChannelLayout([("a", 3), ("a", 2)])
    with pytest.raises(ValueError):
        ChannelLayout([("a", 0)])
    with pytest.raises(ValueError):
        L.sparse([5])


@pytest.mark.parametrize("numba", [True, False])
def test_an_episodes_states_decode_together_as_each_alone(numba, monkeypatch):
    """WireStates (the Engine's decoding: packed states unpacked in one pass, numba's or
    numpy's) gives what decode gives state by state, and a bad state is named by its index."""
    from slearn.shared import index
    from slearn.shared.channels import WireStates

    if not numba:
        monkeypatch.setattr(index, "_numba_kernels", lambda backend: None)
    layout = arm_layout()
    rng = np.random.default_rng(0)
    states = [np.sort(rng.choice(layout.size, k, replace=False)).astype(layout.dtype) for k in (0, 1, 290, 4141, 7)]
    states.append(np.array([layout.size - 1], dtype=layout.dtype))  # the last channel: the tail byte
    wire = [layout.encode(s, form) for s in states for form in (PACKED, SPARSE)]
    got = WireStates(layout, [f for f, _ in wire], [d for _, d in wire])
    assert len(got) == len(wire) and got.packed_row(1) is None and got.packed_row(0) is not None
    for (f, d), s in zip(wire, got):
        assert np.array_equal(s, layout.decode(f, d)) and s.dtype == layout.dtype
    assert got.wire() == wire and got.packed_rows() is None  # some came sparse
    for part in (got[3:9], WireStates(layout, [f for f, _ in wire], [d for _, d in wire])[3:9]):  # read, or not yet
        assert isinstance(part, WireStates) and part.wire() == wire[3:9]
        assert all(np.array_equal(a, b) for a, b in zip(part, got[3:9]))
        assert part.packed_row(0) is None and np.array_equal(part.packed_row(1), got.packed_row(4))
    packed = WireStates(layout, [f for f, _ in wire[::2]], [d for _, d in wire[::2]])
    np.testing.assert_array_equal(packed[1:4].packed_rows(), [pack(s, layout.size) for s in states[1:4]])
    bad = [d for _, d in wire]
    bad[4] = bad[4][:-1]
    with pytest.raises(ValueError, match=r"^\[4\]: packed state must be"):
        WireStates(layout, [f for f, _ in wire], bad)
    bad = [d for _, d in wire]
    bad[10] = bad[10][:-1] + bytes([bad[10][-1] | 1])  # a bit past the last channel
    with pytest.raises(ValueError, match=r"^\[10\]: packed state has bits set past"):
        WireStates(layout, [f for f, _ in wire], bad)


def test_an_episode_sent_as_one_block_of_packed_rows_decodes_as_its_states_one_by_one():
    """A message's states all packed travel as one block of rows (bytes): decoded alone or in a
    batch, an episode so sent is the same as sent state by state; a ragged block, a stray pad
    bit or an empty block is refused, naming the state, and the rest of a batch is taken."""
    from slearn.shared import schemas as S
    from slearn.shared.episode import Episode

    layout = arm_layout()
    rng = np.random.default_rng(1)
    states = [np.sort(rng.choice(layout.size - 1, 290, replace=False)).astype(layout.dtype) for _ in range(11)]
    ep = Episode(states, rng.integers(0, 33, (10, 7)), False, [], "w0", 5.0)
    block = S.encode_episode(ep, layout, "b")
    assert type(block["states"]) is bytes and len(block["states"]) == 11 * layout.n_bytes
    maps = {**block, "id": "m", "states": [S.encode_state(layout, s, PACKED) for s in states]}
    ragged = {**block, "id": "r", "states": block["states"][:-1]}
    stray = {**block, "id": "s", "states": block["states"][:-1] + bytes([block["states"][-1] | 1])}
    empty = {**block, "id": "e", "states": b"", "commands": b""}
    got = S.decode_episodes([block, maps, ragged, stray, empty], layout, 7, 33)
    alone = [S.decode_episode(m, layout, 7, 33) for m in (block, maps)]
    for (_, a), (_, b) in [(got[0], got[1]), (got[0], alone[0]), (alone[0], alone[1])]:
        assert [list(x) for x in a.states] == [list(s) for s in states] == [list(x) for x in b.states]
        np.testing.assert_array_equal(a.states.packed_rows(), b.states.packed_rows())
        np.testing.assert_array_equal(a.commands, b.commands)
    assert got[0][1].states.wire() == alone[1][1].states.wire() == [layout.encode(s, PACKED) for s in states]
    assert S.encode_states(layout, got[0][1].states[2:5]) == block["states"][2 * 518 : 5 * 518]
    assert S.encode_states(layout, got[1][1].states) == block["states"]  # maps of packed states: sent on as a block
    assert "a multiple of 518 bytes, not 5697" in got[2].message
    assert "states[10]: packed state has bits set past the last channel" in got[3].message
    assert "an episode holds 1 to" in got[4].message
    sparse = [layout.sparse([1, 2])]  # the smaller form is sparse: a map each
    assert S.encode_states(layout, sparse) == [{"f": SPARSE, "d": layout.encode(sparse[0])[1]}]
