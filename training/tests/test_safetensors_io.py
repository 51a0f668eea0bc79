"""Our safetensors writer/reader: round trip of every dtype, and refusal of damaged files."""
import json
import struct

import pytest
import torch

from jfd3.safetensors_io import (SafetensorsError, load_safetensors, parse_safetensors,
                                 save_safetensors)


def _file_bytes(header: dict, data: bytes) -> bytes:
    h = json.dumps(header).encode()
    return struct.pack("<Q", len(h)) + h + data


def test_round_trip_all_dtypes(tmp_path):
    tensors = {
        "f32": torch.randn(2, 3),
        "f16": torch.randn(4).half(),
        "bf16": torch.randn(5).bfloat16(),
        "f64": torch.randn(3).double(),
        "i64": torch.tensor([4], dtype=torch.int64),
        "bool": torch.tensor([[True, False, True]]),
        "u8": torch.arange(7, dtype=torch.uint8),
        "scalar": torch.tensor(0.5),
        "empty": torch.zeros(0, 3),
    }
    path = tmp_path / "m.safetensors"
    save_safetensors(str(path), tensors, {"format": "jfd3"})
    back, meta = load_safetensors(str(path))
    assert meta == {"format": "jfd3"}
    assert list(back) == list(tensors)
    for name, t in tensors.items():
        assert back[name].dtype == t.dtype, name
        assert back[name].shape == t.shape, name
        assert torch.equal(back[name], t), name


def test_data_buffer_is_aligned_and_contiguous(tmp_path):
    path = tmp_path / "m.safetensors"
    save_safetensors(str(path), {"a": torch.ones(3), "b": torch.ones(5, dtype=torch.int64)})
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    assert n % 8 == 0
    header = json.loads(raw[8:8 + n])
    assert header["a"]["data_offsets"] == [0, 12]
    assert header["b"]["data_offsets"] == [12, 52]
    assert len(raw) == 8 + n + 52


def test_every_truncation_is_refused(tmp_path):
    path = tmp_path / "m.safetensors"
    save_safetensors(str(path), {"a": torch.randn(4, 4), "b": torch.randn(3)}, {"k": "v"})
    raw = path.read_bytes()
    for cut in range(len(raw)):
        with pytest.raises(SafetensorsError):
            parse_safetensors(raw[:cut], "cut")


@pytest.mark.parametrize("entry,message", [
    ({"dtype": "F32", "shape": [4], "data_offsets": [0, 32]}, "outside"),
    ({"dtype": "F32", "shape": [8], "data_offsets": [0, 16]}, "needs 32"),
    ({"dtype": "Q4", "shape": [4], "data_offsets": [0, 16]}, "unsupported dtype"),
    ({"dtype": "F32", "shape": [-4], "data_offsets": [0, 16]}, "non-negative"),
    ({"dtype": "F32", "shape": [4]}, "data_offsets"),
    ({"dtype": "F32", "shape": [2 ** 40, 2 ** 40], "data_offsets": [0, 16]}, "needs"),
])
def test_lying_headers_name_the_tensor(entry, message):
    with pytest.raises(SafetensorsError) as err:
        parse_safetensors(_file_bytes({"w": entry}, bytes(16)), "bad.safetensors")
    assert "'w'" in str(err.value) and message in str(err.value)


def test_overlap_and_bad_json_and_missing_file(tmp_path):
    header = {"a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
              "b": {"dtype": "F32", "shape": [2], "data_offsets": [4, 12]}}
    with pytest.raises(SafetensorsError, match="overlaps"):
        parse_safetensors(_file_bytes(header, bytes(16)))
    with pytest.raises(SafetensorsError, match="not valid JSON"):
        parse_safetensors(struct.pack("<Q", 5) + b"{oops")
    with pytest.raises(SafetensorsError, match="exceeds the file"):
        parse_safetensors(struct.pack("<Q", 1 << 40) + b"{}")
    with pytest.raises(SafetensorsError, match="cannot open"):
        load_safetensors(str(tmp_path / "absent.safetensors"))


def test_metadata_must_be_strings(tmp_path):
    with pytest.raises(SafetensorsError, match="must be a string"):
        save_safetensors(str(tmp_path / "m.safetensors"), {"a": torch.ones(1)}, {"n": 3})
    with pytest.raises(SafetensorsError, match="strings"):
        parse_safetensors(_file_bytes({"__metadata__": {"n": 3}}, b""))
