"""Reading PyTorch files without torch (aope_agents.learned.torch_file): the same arrays as torch.load for what
torch.save writes, refusals that name the file for anything else, and agent processes that never import torch."""

from __future__ import annotations

import io
import pickle
import subprocess
import sys
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch
from learned_support import Actor

from aope_agents.learned.checkpoint import CheckpointError, read_checkpoint
from aope_agents.learned.policy import BUNDLED_DIR
from aope_agents.learned.torch_file import TorchFileError, read_tensors
from aope_agents.policies.registry import resolve
from aope_sim_node.sim.orders import load_orders

ROOT = Path(__file__).resolve().parents[1]
BUNDLED_FILES = sorted(BUNDLED_DIR.glob("*/*.pt"))


def _saved(value: object) -> bytes:
    stream = io.BytesIO()
    torch.save(value, stream)
    return stream.getvalue()


def _assert_same(ours: object, theirs: object) -> None:
    """Equal structure, and each array the tensor's dtype, shape and bits."""
    if isinstance(theirs, torch.Tensor):
        assert isinstance(ours, np.ndarray) and ours.flags.c_contiguous and ours.flags.writeable
        expected = theirs.numpy()
        assert (ours.dtype, ours.shape) == (expected.dtype, expected.shape)
        assert ours.tobytes() == np.ascontiguousarray(expected).tobytes()
        return
    assert type(ours) is type(theirs) and list(ours) == list(theirs)  # type: ignore[call-overload]
    for key in theirs:  # type: ignore[attr-defined]
        _assert_same(ours[key], theirs[key])  # type: ignore[index]


def test_bundled_files_read_as_torch_load_reads_them() -> None:
    assert BUNDLED_FILES
    for path in BUNDLED_FILES:
        _assert_same(read_tensors(path.read_bytes()), torch.load(path, weights_only=True))


def _cases() -> dict[str, object]:
    base = torch.arange(60, dtype=torch.float64).reshape(6, 10)
    return {
        "a module's state_dict": Actor(5, 3, torch.Generator().manual_seed(1)).state_dict(),
        "views of one storage": {"t": base.t(), "row": base[2], "column": base[:, 3], "every other": base[::2, 1::3],
                                 "whole": base},
        "every numpy dtype": {str(dtype): torch.arange(-3, 4).to(dtype) for dtype in
                              (torch.float32, torch.float16, torch.int64, torch.int32, torch.int16, torch.int8,
                               torch.uint8, torch.bool)},
        "scalars, empty tensors, nesting": {"scalar": torch.tensor(2.5), "empty": torch.zeros(0, 4),
                                            "nested": {"inner": OrderedDict(x=torch.ones(2))}},
    }


@pytest.mark.parametrize("what", list(_cases()))
def test_what_torch_save_writes_reads_as_torch_load_reads_it(what: str) -> None:
    value = _cases()[what]
    loaded = read_tensors(_saved(value))
    _assert_same(loaded, torch.load(io.BytesIO(_saved(value)), weights_only=True))
    if isinstance(value, OrderedDict):  # a state_dict carries the modules' versions
        assert loaded._metadata == value._metadata


class _Exploit:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, ...]:
        return (open, (str(self.marker), "w"))


def _with_pickle(archive_bytes: bytes, payload: bytes) -> bytes:
    """The archive with its data.pkl replaced by `payload`."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(archive_bytes)) as source, zipfile.ZipFile(out, "w") as target:
        for info in source.infolist():
            target.writestr(info, payload if info.filename.endswith("/data.pkl") else source.read(info))
    return out.getvalue()


def test_a_checkpoint_file_that_is_not_tensors_is_refused_naming_the_file(tmp_path: Path) -> None:
    checkpoint = tmp_path / "cdsc"
    checkpoint.mkdir()
    for path in BUNDLED_DIR.joinpath("cdsc_LM").iterdir():
        (checkpoint / path.name).write_bytes(path.read_bytes())
    good = (checkpoint / "actor_PC.pt").read_bytes()
    marker = tmp_path / "ran"
    # a pickle that would run code when loaded: never run, refused
    (checkpoint / "actor_PC.pt").write_bytes(_with_pickle(good, pickle.dumps({"x": _Exploit(marker)}, protocol=2)))
    with pytest.raises(CheckpointError, match=r"actor_PC\.pt: it holds io\.open, and only tensors .* are read"):
        read_checkpoint(checkpoint)
    assert not marker.exists()
    # cut short, as a copy interrupted midway: one short line, not the zip reader's
    (checkpoint / "actor_PC.pt").write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError) as cut:
        read_checkpoint(checkpoint)
    assert str(cut.value) == (f"{checkpoint / 'actor_PC.pt'}: truncated or corrupt ({len(good) // 2} bytes, not a"
                              f" whole PyTorch file)")
    # one weight changed inside the archive: its checksum says so before any weight is used
    damaged = bytearray(good)
    damaged[good.index(b"data/0") + 200] ^= 0xFF
    (checkpoint / "actor_PC.pt").write_bytes(bytes(damaged))
    with pytest.raises(CheckpointError, match=r"actor_PC\.pt: damaged \(BadZipFile: Bad CRC-32"):
        read_checkpoint(checkpoint)
    # float64 weights where the format says float32
    (checkpoint / "actor_PC.pt").write_bytes(_saved({key: torch.from_numpy(value).double() for key, value in
                                                     read_checkpoint(BUNDLED_DIR / "cdsc_LM").actors["PC"].items()}))
    with pytest.raises(CheckpointError, match=r"actor_PC\.pt: actor\.0\.weight is float64, expected float32"):
        read_checkpoint(checkpoint)


def test_storage_refusals() -> None:
    good = _saved({"w": torch.ones(4)})
    with zipfile.ZipFile(io.BytesIO(good)) as archive:
        prefix = next(name for name in archive.namelist() if name.endswith("data.pkl"))[: -len("data.pkl")]
        entries = {name: archive.read(name) for name in archive.namelist()}
    for change, message in ((lambda e: e.pop(f"{prefix}data/0"), "storage 0 is missing"),
                            (lambda e: e.update({f"{prefix}data/0": b"\0" * 12}), "storage 0 holds 12 bytes"),
                            (lambda e: e.update({f"{prefix}byteorder": b"big"}), "big-endian")):
        changed = dict(entries)
        change(changed)
        out = io.BytesIO()
        with zipfile.ZipFile(out, "w") as archive:
            for name, data in changed.items():
                archive.writestr(name, data)
        with pytest.raises(TorchFileError, match=message):
            read_tensors(out.getvalue())


def test_acting_with_the_bundled_policy_does_not_import_torch() -> None:
    """What an agent process does with `--policy cdsc`: resolve it (read the checkpoint), act for a whole episode."""
    program = (
        "import sys\n"
        "from aope_agents.policies.registry import resolve\n"
        "from aope_agents.rollout.episode import run_episode\n"
        "from aope_sim_node.sim.orders import load_orders\n"
        "from aope_sim_node.sim.simulator import Simulator\n"
        "orders = load_orders('LM')\n"
        "policy = resolve('cdsc', orders)\n"
        "end = run_episode(Simulator(orders), policy, 10001)\n"
        "print(policy.name, end.t_end, 'torch' in sys.modules)\n")
    result = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 0, result.stderr
    name, _, imported = result.stdout.split()
    assert name == resolve("cdsc", load_orders("LM")).name and imported == "False", result.stdout
