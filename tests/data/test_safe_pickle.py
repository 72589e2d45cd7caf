"""The restricted unpickler: data loads, code never runs, bad files give clear errors."""
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from dtpp_jax.data import safe_pickle
from shared_data import SCENARIONET_DIR, require

SAMPLE = {
    "array": np.arange(6, dtype=np.float32).reshape(2, 3),
    "fortran": np.asfortranarray(np.ones((2, 3))),
    "strings": np.array(["a", "bc"]),
    "objects": np.array([None, 1, "x"], dtype=object),
    "scalar64": np.float64(3.5),
    "int64": np.int64(-4),
    "dtype": np.dtype("<f4"),
    "set": {1, 2},
    "frozen": frozenset({3}),
    "tuples": [(1.0, 2.0), (3.0, 4.0)],
    "bytes": b"\x00\xff",
    "bytearray": bytearray(b"ab"),
    "complex": complex(1, -2),
    "slice": slice(1, 5, 2),
    "nested": {"none": None, "bool": True, "str": "text"},
}


def _same(a, b) -> bool:
    if isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and all(x == y for x, y in zip(a.ravel().tolist(), b.ravel().tolist())))
    return type(a) is type(b) and a == b


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_round_trip_of_numpy_and_builtins(protocol):
    loaded = safe_pickle.loads(pickle.dumps(SAMPLE, protocol=protocol))
    assert loaded.keys() == SAMPLE.keys()
    for key, value in SAMPLE.items():
        assert _same(loaded[key], value), key


def test_old_numpy_module_name_is_mapped():
    data = pickle.dumps(np.arange(4.0), protocol=2)  # text GLOBAL opcodes: safe to rename
    assert b"numpy._core.multiarray" in data
    old = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    np.testing.assert_array_equal(safe_pickle.loads(old), np.arange(4.0))


class _RunsShell:
    def __init__(self, command):
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


class _RunsSubprocess:
    def __init__(self, argv):
        self.argv = argv

    def __reduce__(self):
        return subprocess.check_call, (self.argv,)


def _payloads(marker):
    touch = [sys.executable, "-c", f"open({str(marker)!r}, 'w').write('ran')"]
    return {
        "os.system": _RunsShell(f"echo ran > {marker}"),
        "subprocess": _RunsSubprocess(touch),
        "hidden in data": {"tracks": [np.zeros(3), {"x": _RunsShell(f"echo ran > {marker}")}]},
    }


@pytest.mark.parametrize("name", ["os.system", "subprocess", "hidden in data"])
def test_code_in_a_pickle_never_runs(tmp_path, name):
    marker = tmp_path / "marker"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(_payloads(marker)[name], protocol=4))
    with pytest.raises(safe_pickle.UnsafePickleError) as err:
        safe_pickle.load(path)
    message = str(err.value)
    assert str(path) in message
    assert any(s in message for s in ("system", "check_call")), message
    assert not marker.exists()
    # Control: the payload is live, the plain unpickler does run it.
    pickle.loads(path.read_bytes())
    assert marker.exists()


@pytest.mark.parametrize("global_name", [b"builtins\neval", b"builtins\ngetattr",
                                         b"numpy\nload", b"posix\nsystem"])
def test_other_globals_are_refused(global_name):
    data = b"c" + global_name + b"\n(S'1'\ntR."  # protocol 0: global(arg)
    with pytest.raises(safe_pickle.UnsafePickleError, match=global_name.split(b"\n")[1].decode()):
        safe_pickle.loads(data, source="crafted.pkl")


def test_persistent_ids_are_refused():
    with pytest.raises(safe_pickle.UnsafePickleError, match="persistent"):
        safe_pickle.loads(b"Pabc\n.", source="crafted.pkl")


@pytest.mark.parametrize("content", [b"", b"not a pickle at all", b"\x80\x04\x95"])
def test_garbage_is_a_clear_error(tmp_path, content):
    path = tmp_path / "bad.pkl"
    path.write_bytes(content)
    with pytest.raises(safe_pickle.CorruptPickleError, match=str(path)):
        safe_pickle.load(path)


def test_truncated_file_is_a_clear_error(tmp_path):
    data = pickle.dumps(SAMPLE, protocol=4)
    for cut in (1, len(data) // 3, len(data) - 1):
        path = tmp_path / f"cut{cut}.pkl"
        path.write_bytes(data[:cut])
        with pytest.raises(safe_pickle.CorruptPickleError, match=str(path)):
            safe_pickle.load(path)


def test_size_limit(tmp_path):
    path = tmp_path / "big.pkl"
    path.write_bytes(pickle.dumps(np.zeros(1000)))
    with pytest.raises(safe_pickle.CorruptPickleError, match="exceeds"):
        safe_pickle.load(path, max_bytes=100)


def test_shared_scenarios_load_exactly_as_pickle_does():
    files = sorted(require(SCENARIONET_DIR).rglob("*.pkl"))
    assert files
    for path in files[::10]:
        with open(path, "rb") as handle:
            trusted = pickle.load(handle)
        _assert_equal_trees(safe_pickle.load(path), trusted, str(path))


def _assert_equal_trees(a, b, where):
    assert type(a) is type(b), where
    if isinstance(b, dict):
        assert list(a) == list(b), where
        for key in b:
            _assert_equal_trees(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(b, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_equal_trees(x, y, f"{where}[{i}]")
    elif isinstance(b, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b or (a != a and b != b), where
