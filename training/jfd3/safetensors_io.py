"""Our own safetensors writer and validating reader (no extra packages).

The format (also documented in include/jfd3/safetensors.h, the C++ reader):
  uint64 little-endian N | N bytes of JSON header | data buffer
The header maps each tensor name to {"dtype", "shape", "data_offsets": [begin, end]} (offsets
into the data buffer) and may hold "__metadata__": {str: str}. Tensors are row-major,
little-endian, stored back to back in the order written, with no gaps.

The reader checks everything before trusting it: the header length against the file size, each
offset pair against the buffer, each byte count against dtype and shape, and overlaps. Every
problem raises SafetensorsError naming the file and the tensor.
"""
from __future__ import annotations

import json
import os
import struct
import tempfile
from typing import Dict, Mapping, Tuple

import numpy as np
import torch

# safetensors dtype name <-> torch dtype. bfloat16 has no numpy dtype; it travels as uint16 bits.
_TORCH_BY_NAME = {
    "F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
    "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8,
    "U8": torch.uint8, "BOOL": torch.bool,
}
_NAME_BY_TORCH = {v: k for k, v in _TORCH_BY_NAME.items()}
_ITEMSIZE = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1,
             "U8": 1, "BOOL": 1}
# A JFD3 header is about 60 kB; a length field beyond this is corruption, not a model.
MAX_HEADER_BYTES = 64 << 20


class SafetensorsError(ValueError):
    """A safetensors file is missing, truncated, or its header contradicts its contents."""


def dtype_name(dtype: torch.dtype) -> str:
    if dtype not in _NAME_BY_TORCH:
        raise SafetensorsError(f"dtype {dtype} cannot be stored in safetensors")
    return _NAME_BY_TORCH[dtype]


def _tensor_bytes(t: torch.Tensor) -> bytes:
    t = t.detach().cpu().contiguous()
    if t.dtype == torch.bfloat16:
        return t.view(torch.int16).numpy().astype("<i2").tobytes()
    arr = t.numpy()
    return arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()


def save_safetensors(path: str, tensors: Mapping[str, torch.Tensor],
                     metadata: Mapping[str, str] | None = None) -> None:
    """Write `tensors` (name -> tensor) and string `metadata` to `path`, atomically.

    Tensors that share storage (e.g. decoder.up and decoder.decoder.up) are written as
    independent copies: safetensors has no aliasing.
    """
    header: Dict[str, object] = {}
    if metadata:
        for key, value in metadata.items():
            if not isinstance(value, str):
                raise SafetensorsError(f"metadata['{key}'] must be a string, got {type(value)}")
        header["__metadata__"] = dict(metadata)
    blobs = []
    offset = 0
    for name, t in tensors.items():
        blob = _tensor_bytes(t)
        header[name] = {"dtype": dtype_name(t.dtype), "shape": list(t.shape),
                        "data_offsets": [offset, offset + len(blob)]}
        blobs.append(blob)
        offset += len(blob)
    header_bytes = json.dumps(header, separators=(",", ":")).encode("utf-8")
    header_bytes += b" " * (-len(header_bytes) % 8)  # keep the data buffer 8-byte aligned
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".safetensors")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(struct.pack("<Q", len(header_bytes)))
            f.write(header_bytes)
            for blob in blobs:
                f.write(blob)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; a model file is for everyone
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def parse_safetensors(data: bytes, origin: str = "<bytes>"
                      ) -> Tuple[Dict[str, torch.Tensor], Dict[str, str]]:
    """Validate and decode a safetensors byte string into (tensors, metadata)."""
    if len(data) < 8:
        raise SafetensorsError(f"{origin}: truncated ({len(data)} bytes; a safetensors file "
                               "starts with an 8-byte header length)")
    (header_len,) = struct.unpack("<Q", data[:8])
    if header_len > MAX_HEADER_BYTES or header_len > len(data) - 8:
        raise SafetensorsError(f"{origin}: header length {header_len} exceeds the file "
                               f"({len(data)} bytes): truncated or not a safetensors file")
    try:
        header = json.loads(data[8:8 + header_len].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise SafetensorsError(f"{origin}: header is not valid JSON ({err})") from None
    if not isinstance(header, dict):
        raise SafetensorsError(f"{origin}: header is not a JSON object")
    buffer = memoryview(data)[8 + header_len:]
    metadata = header.pop("__metadata__", {}) or {}
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise SafetensorsError(f"{origin}: __metadata__ must map strings to strings")
    tensors: Dict[str, torch.Tensor] = {}
    spans = []
    for name, entry in header.items():
        where = f"{origin}: tensor '{name}'"
        if not isinstance(entry, dict) or not {"dtype", "shape", "data_offsets"} <= entry.keys():
            raise SafetensorsError(f"{where}: header entry needs dtype, shape and data_offsets")
        dtype, shape, offsets = entry["dtype"], entry["shape"], entry["data_offsets"]
        if dtype not in _TORCH_BY_NAME:
            raise SafetensorsError(f"{where}: unsupported dtype '{dtype}'")
        if (not isinstance(shape, list)
                or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0
                           for d in shape)):
            raise SafetensorsError(f"{where}: shape must be a list of non-negative integers")
        if (not isinstance(offsets, list) or len(offsets) != 2
                or not all(isinstance(o, int) and o >= 0 for o in offsets)):
            raise SafetensorsError(f"{where}: data_offsets must be two non-negative integers")
        begin, end = offsets
        if begin > end or end > len(buffer):
            raise SafetensorsError(f"{where}: data_offsets [{begin}, {end}) lie outside the "
                                   f"{len(buffer)}-byte data buffer (truncated file?)")
        numel = int(np.prod(shape, dtype=object)) if shape else 1
        expected = numel * _ITEMSIZE[dtype]
        if end - begin != expected:
            raise SafetensorsError(f"{where}: holds {end - begin} bytes but {dtype} {shape} "
                                   f"needs {expected}")
        raw = bytes(buffer[begin:end])
        if dtype == "BF16":
            t = torch.from_numpy(np.frombuffer(raw, dtype="<i2").copy()).view(torch.bfloat16)
        elif dtype == "BOOL":
            t = torch.from_numpy(np.frombuffer(raw, dtype=np.uint8).copy() != 0)
        else:
            np_dtype = torch.empty(0, dtype=_TORCH_BY_NAME[dtype]).numpy().dtype
            t = torch.from_numpy(np.frombuffer(raw, dtype=np_dtype.newbyteorder("<"))
                                 .astype(np_dtype).copy())
        tensors[name] = t.reshape(shape)
        spans.append((begin, end, name))
    spans.sort()
    for (b0, e0, n0), (b1, _, n1) in zip(spans, spans[1:]):
        if e0 > b1 and e0 > b0:
            raise SafetensorsError(f"{origin}: tensor '{n1}' overlaps the bytes of tensor '{n0}'")
    return tensors, dict(metadata)


def load_safetensors(path: str) -> Tuple[Dict[str, torch.Tensor], Dict[str, str]]:
    """Read and validate `path`; returns (tensors in file order, metadata)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as err:
        raise SafetensorsError(f"{path}: cannot open the model file ({err.strerror})") from None
    return parse_safetensors(data, path)
