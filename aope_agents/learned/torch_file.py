"""The tensors of a PyTorch file as numpy arrays, read without torch: what an agent process needs of a checkpoint.

torch.save (since PyTorch 1.6) writes a zip archive whose entries all sit under one directory <name>/:

    <name>/data.pkl      a pickle of the saved object, each tensor in it rebuilt by torch._utils.
                         _rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks[, metadata]) from
                         a storage given as the persistent id ('storage', torch.<Type>Storage, key, location, numel)
    <name>/data/<key>    that storage's raw bytes, little-endian (as <name>/byteorder says, where present)
    <name>/version, …    torch's own bookkeeping (not needed here)

read_tensors unpickles data.pkl with an Unpickler that knows nothing but dicts, OrderedDicts, tensors and their
storages; any other global in the pickle is refused, so that a file cannot run code when it is read (torch.load
runs what a pickle asks unless weights_only=True). It costs milliseconds where importing torch costs seconds of a
launch's start-up, in each of the four agent processes (README, "Policies"). Files in the format before
PyTorch 1.6, a bare pickle, are recognised (is_legacy_torch_file) and left to torch.
"""

from __future__ import annotations

import io
import pickle
import re
import zipfile
from collections import OrderedDict
from typing import Any

import numpy as np

__all__ = ["TorchFileError", "is_legacy_torch_file", "read_tensors"]

_STORAGE_DTYPES = {
    "FloatStorage": "f4", "DoubleStorage": "f8", "HalfStorage": "f2", "LongStorage": "i8", "IntStorage": "i4",
    "ShortStorage": "i2", "CharStorage": "i1", "ByteStorage": "u1", "BoolStorage": "b1",
}
"""torch's storage types that numpy can hold, by class name (torch.<name>), with numpy's type code."""
_PICKLE_ENTRY = re.compile(r"[^/]+/data\.pkl")
_LEGACY_MAGIC = b"\x80\x02\x8a\x0a\x6c\xfc\x9c\x46\xf9\x20\x6a\xa8\x50\x19"
"""The start of a file in torch's format before 1.6: pickle protocol 2, then the magic number 0x1950a86a20f9469cfc6c."""


class TorchFileError(ValueError):
    """A file that is no PyTorch file of tensors, a damaged one, or one that holds more than tensors and dicts."""


class _StorageType:
    def __init__(self, name: str, code: str) -> None:
        self.name = name
        self.code = code


def _rebuild_tensor(storage: np.ndarray, offset: int, size: tuple[int, ...], stride: tuple[int, ...],
                    *_flags: Any) -> np.ndarray:
    """torch._utils._rebuild_tensor_v2: the view (offset, size, stride in elements) of a storage, as an array of its
    own (writable, C-contiguous); requires_grad, hooks and metadata mean nothing to an array."""
    if len(size) != len(stride) or offset < 0 or any(n < 0 for n in size) or any(s < 0 for s in stride):
        raise TorchFileError(f"a tensor of impossible size {list(size)}, stride {list(stride)} or offset {offset}")
    if 0 in size:
        return np.zeros(size, storage.dtype)
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= storage.size:
        raise TorchFileError(f"a tensor of size {list(size)}, stride {list(stride)} and offset {offset} reaches past"
                             f" its storage of {storage.size} elements")
    view = np.lib.stride_tricks.as_strided(storage[offset:], shape=size,
                                           strides=[s * storage.itemsize for s in stride], writeable=False)
    return np.array(view, order="C")


class _Unpickler(pickle.Unpickler):
    def __init__(self, archive: zipfile.ZipFile, prefix: str) -> None:
        self.archive = archive
        self.prefix = prefix
        self.storages: dict[str, np.ndarray] = {}
        super().__init__(io.BytesIO(archive.read(f"{prefix}data.pkl")))

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("collections", "OrderedDict"):
            return OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name, _STORAGE_DTYPES[name])
        raise TorchFileError(f"it holds {module}.{name}, and only tensors (of the types numpy has), dicts and"
                             f" OrderedDicts are read")

    def persistent_load(self, pid: Any) -> np.ndarray:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType)):
            raise TorchFileError(f"unknown persistent id {pid!r} in data.pkl")
        _, kind, key, _location, numel = pid
        if key not in self.storages:
            dtype = np.dtype(kind.code).newbyteorder("<")
            try:
                data = self.archive.read(f"{self.prefix}data/{key}")
            except KeyError:
                raise TorchFileError(f"storage {key} is missing") from None
            if len(data) != numel * dtype.itemsize:
                raise TorchFileError(f"storage {key} holds {len(data)} bytes, {kind.name} of {numel} elements"
                                     f" needs {numel * dtype.itemsize}")
            self.storages[key] = np.frombuffer(data, dtype)
        return self.storages[key]


def is_legacy_torch_file(data: bytes) -> bool:
    """The bytes of a file that torch before 1.6 wrote (or torch.save(..., _use_new_zipfile_serialization=False))."""
    return data.startswith(_LEGACY_MAGIC)


def read_tensors(data: bytes) -> Any:
    """The object that torch.save wrote into these bytes, each tensor a numpy array of its dtype. TorchFileError
    says what is wrong, without the file's name (the caller knows it)."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile:  # a zip archive's directory is at its end, which a cut file lacks
        if is_legacy_torch_file(data):
            raise TorchFileError("in torch's format before 1.6, not a zip archive") from None
        raise TorchFileError(f"truncated or corrupt ({len(data)} bytes, not a whole PyTorch file)") from None
    with archive:
        pickles = [name for name in archive.namelist() if _PICKLE_ENTRY.fullmatch(name)]
        if len(pickles) != 1:
            raise TorchFileError(f"expected one <name>/data.pkl in the zip archive, found {len(pickles)}")
        prefix = pickles[0][: -len("data.pkl")]
        try:
            if f"{prefix}byteorder" in archive.namelist() and archive.read(f"{prefix}byteorder") != b"little":
                raise TorchFileError("its tensors are big-endian (written on such a machine): only little-endian"
                                     " files are read")
            return _Unpickler(archive, prefix).load()
        except TorchFileError:
            raise
        except (zipfile.BadZipFile, EOFError, OSError, pickle.UnpicklingError) as error:
            raise TorchFileError(f"damaged ({type(error).__name__}: {error})") from None
        except (TypeError, ValueError, AttributeError, IndexError, KeyError) as error:
            raise TorchFileError(f"data.pkl is no pickle of tensors ({type(error).__name__}: {error})") from None
