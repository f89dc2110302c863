"""The restricted unpickler: numpy arrays and plain types load, anything else is refused with the file named."""
import builtins
import collections
import pickle
import subprocess

import numpy as np
import pytest

from fedrsu.data.rsusf.safe_npy import UnsafeFileError, load_sample_dict


class _Call:
    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return (self.fn, self.args)


def _npy(path, obj):
    np.save(path, np.array(obj, dtype=object), allow_pickle=True)
    return path


def test_arrays_scalars_and_plain_types_load(tmp_path):
    d = {"pc1": np.ones((4, 3), np.float32), "idx": np.arange(3), "scale": np.float64(2.5), "names": ["a", ("b", 1)],
         "nested": collections.OrderedDict(k=np.zeros(2, bool)), "none": None, "blob": b"xy"}
    for path in (_npy(tmp_path / "a.npy", d), tmp_path / "b.pkl"):
        if path.suffix == ".pkl":
            path.write_bytes(pickle.dumps(d, protocol=5))
        got = load_sample_dict(path)
        assert got["scale"] == 2.5 and got["names"] == ["a", ("b", 1)] and got["none"] is None and got["blob"] == b"xy"
        assert np.array_equal(got["pc1"], d["pc1"]) and got["pc1"].dtype == np.float32
        assert np.array_equal(got["nested"]["k"], d["nested"]["k"])


@pytest.mark.parametrize("payload, name", [
    (_Call(builtins.eval, "1+1"), "builtins.eval"),
    (_Call(subprocess.call, ["true"]), "subprocess.call"),
    (_Call(np.load, "x.npy"), "numpy.load"),
    (_Call(getattr, "abc", "upper"), "builtins.getattr"),
])
def test_other_globals_are_refused_and_name_the_file(tmp_path, payload, name):
    path = _npy(tmp_path / "evil.npy", {"pc1": payload})
    with pytest.raises(UnsafeFileError, match=name.replace(".", r"\.")) as err:
        load_sample_dict(path)
    assert str(path) in str(err.value) and err.value.path == str(path)


@pytest.mark.parametrize("content, message", [
    (b"", "neither an .npy file nor a pickle"),
    (b"hello world", "neither an .npy file nor a pickle"),
    (b"\x80\x04\x95garbage", "corrupt pickle"),
])
def test_garbage_fails_clearly(tmp_path, content, message):
    path = tmp_path / "bad.npy"
    path.write_bytes(content)
    with pytest.raises(UnsafeFileError, match=message):
        load_sample_dict(path)


def test_non_dict_payloads_fail(tmp_path):
    with pytest.raises(UnsafeFileError, match="expected a dict"):
        load_sample_dict(_npy(tmp_path / "list.npy", [1, 2]))
    path = tmp_path / "arr.npy"
    np.save(path, np.zeros((2, 3)))
    with pytest.raises(UnsafeFileError, match="plain float64 array"):
        load_sample_dict(path)
    with pytest.raises(UnsafeFileError, match="cannot be read"):
        load_sample_dict(tmp_path / "missing.npy")
