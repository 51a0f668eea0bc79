// Reader for the model weight file format of jfd3_ros: safetensors.
//
// File layout (all integers little-endian):
//
//   offset 0      uint64  N          length in bytes of the JSON header that follows
//   offset 8      N bytes            UTF-8 JSON object, optionally padded with spaces:
//                                      { "<tensor name>": { "dtype": "F32",
//                                                           "shape": [d0, d1, ...],
//                                                           "data_offsets": [begin, end] },
//                                        ...,
//                                        "__metadata__": { "<key>": "<string>", ... } }
//   offset 8+N    the data buffer;   tensor bytes are data[begin, end), row-major (C order),
//                                    little-endian, end - begin == prod(shape) * sizeof(dtype)
//
// Tensor names are the official PyTorch state_dict keys of jfd3_spec.md Appendix A. The jfd3
// `__metadata__` keys (all values are strings; structured values are JSON text) are written by
// training/jfd3/safetensors_io.py: format ("jfd3"), format_version, arch, num_classes,
// class_names (JSON list), input_size (JSON [H, W]), activation, hpf (JSON object), preprocess
// (JSON object), trained_on.
//
// The reader trusts nothing it has not checked: the header length against the file size, every
// offset pair against the data buffer, every byte count against dtype and shape (with overflow
// checks), and that no two tensors overlap. Any violation throws jfd3::Error naming the file and
// the first tensor at fault.
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

namespace jfd3 {

enum class DType { kF64, kF32, kF16, kBF16, kI64, kI32, kI16, kI8, kU8, kBool };

// "F32" -> DType::kF32 etc.; throws jfd3::Error for an unknown name.
DType dtype_from_string(const std::string& name);
const char* dtype_name(DType dtype);
std::size_t dtype_size(DType dtype);

// One tensor of a loaded file. `data` points into the file's buffer (owned by SafetensorsFile).
struct TensorRecord {
  std::string name;
  DType dtype = DType::kF32;
  std::vector<int64_t> shape;
  const uint8_t* data = nullptr;
  std::size_t nbytes = 0;

  int64_t numel() const;
  std::string shape_string() const;  // "[16, 3, 3, 3]"
};

class SafetensorsFile {
 public:
  // Reads and validates the whole file. Throws jfd3::Error if it cannot be opened or is malformed.
  static SafetensorsFile load(const std::string& path);
  // Same validation on bytes already in memory; `origin` names them in error messages.
  static SafetensorsFile parse(std::vector<uint8_t> bytes, const std::string& origin);

  const std::string& origin() const { return origin_; }
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  // The tensor names in file order of their data offsets.
  std::vector<std::string> names() const;
  bool contains(const std::string& name) const { return index_.count(name) != 0; }

  // nullptr when absent.
  const TensorRecord* find(const std::string& name) const;
  // The tensor `name`, which must exist with exactly `shape`; any dtype. Throws jfd3::Error
  // naming the tensor, the expected and the found shape otherwise.
  const TensorRecord& require(const std::string& name, const std::vector<int64_t>& shape) const;
  // The tensor's values converted to float (from F32, F16, BF16, F64 or an integer/bool dtype).
  std::vector<float> to_float(const TensorRecord& tensor) const;
  // require() + to_float().
  std::vector<float> read_float(const std::string& name, const std::vector<int64_t>& shape) const;

  // Move-only: the records point into bytes_, whose buffer a move keeps and a copy would not.
  SafetensorsFile(SafetensorsFile&&) = default;
  SafetensorsFile& operator=(SafetensorsFile&&) = default;
  SafetensorsFile(const SafetensorsFile&) = delete;
  SafetensorsFile& operator=(const SafetensorsFile&) = delete;

 private:
  SafetensorsFile() = default;

  std::string origin_;
  std::vector<uint8_t> bytes_;
  std::vector<TensorRecord> tensors_;
  std::map<std::string, std::size_t> index_;
  std::map<std::string, std::string> metadata_;
};

}  // namespace jfd3
