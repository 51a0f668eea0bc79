// Validating safetensors reader; the format is documented in include/jfd3/safetensors.h.
#include "jfd3/safetensors.h"

#include <algorithm>
#include <cstring>
#include <fstream>
#include <limits>
#include <sstream>

#include <nlohmann/json.hpp>

#include "jfd3/error.h"

namespace jfd3 {
namespace {

// A header larger than this is not a weight file of ours (the JFD3-N header is ~60 kB); refusing
// it early keeps a corrupt length field from making us allocate gigabytes.
constexpr uint64_t kMaxHeaderBytes = 64u << 20;

uint64_t read_le_u64(const uint8_t* p) {
  uint64_t v = 0;
  for (int i = 7; i >= 0; --i) v = (v << 8) | p[i];
  return v;
}

float half_to_float(uint16_t h) {
  const uint32_t sign = static_cast<uint32_t>(h >> 15) << 31;
  const uint32_t exponent = (h >> 10) & 0x1f;
  uint32_t mantissa = h & 0x3ff;
  uint32_t bits;
  if (exponent == 0) {
    if (mantissa == 0) {
      bits = sign;  // signed zero
    } else {        // subnormal: renormalise
      int e = -1;
      do {
        ++e;
        mantissa <<= 1;
      } while ((mantissa & 0x400) == 0);
      bits = sign | static_cast<uint32_t>(127 - 15 - e) << 23 | (mantissa & 0x3ff) << 13;
    }
  } else if (exponent == 31) {
    bits = sign | 0x7f800000u | mantissa << 13;  // inf / NaN
  } else {
    bits = sign | (exponent + 127 - 15) << 23 | mantissa << 13;
  }
  float f;
  std::memcpy(&f, &bits, sizeof f);
  return f;
}

template <typename T>
T load_le(const uint8_t* p) {
  T v;
  std::memcpy(&v, p, sizeof v);  // the engine targets little-endian hosts only (x86-64, aarch64)
  return v;
}

}  // namespace

DType dtype_from_string(const std::string& name) {
  static const std::map<std::string, DType> kNames = {
      {"F64", DType::kF64}, {"F32", DType::kF32},  {"F16", DType::kF16}, {"BF16", DType::kBF16},
      {"I64", DType::kI64}, {"I32", DType::kI32},  {"I16", DType::kI16}, {"I8", DType::kI8},
      {"U8", DType::kU8},   {"BOOL", DType::kBool}};
  const auto it = kNames.find(name);
  if (it == kNames.end()) throw Error("", "unsupported dtype '" + name + "'");
  return it->second;
}

const char* dtype_name(DType dtype) {
  switch (dtype) {
    case DType::kF64:
      return "F64";
    case DType::kF32:
      return "F32";
    case DType::kF16:
      return "F16";
    case DType::kBF16:
      return "BF16";
    case DType::kI64:
      return "I64";
    case DType::kI32:
      return "I32";
    case DType::kI16:
      return "I16";
    case DType::kI8:
      return "I8";
    case DType::kU8:
      return "U8";
    case DType::kBool:
      return "BOOL";
  }
  return "?";
}

std::size_t dtype_size(DType dtype) {
  switch (dtype) {
    case DType::kF64:
    case DType::kI64:
      return 8;
    case DType::kF32:
    case DType::kI32:
      return 4;
    case DType::kF16:
    case DType::kBF16:
    case DType::kI16:
      return 2;
    case DType::kI8:
    case DType::kU8:
    case DType::kBool:
      return 1;
  }
  return 0;
}

int64_t TensorRecord::numel() const {
  int64_t n = 1;
  for (int64_t d : shape) n *= d;
  return n;
}

std::string TensorRecord::shape_string() const {
  std::ostringstream out;
  out << '[';
  for (std::size_t i = 0; i < shape.size(); ++i) out << (i ? ", " : "") << shape[i];
  out << ']';
  return out.str();
}

SafetensorsFile SafetensorsFile::load(const std::string& path) {
  std::ifstream in(path, std::ios::binary | std::ios::ate);
  if (!in) throw Error(path, "cannot open the model file (missing or unreadable)");
  const std::streamoff size = in.tellg();
  if (size < 0) throw Error(path, "cannot determine the file size");
  std::vector<uint8_t> bytes(static_cast<std::size_t>(size));
  in.seekg(0);
  if (size > 0 && !in.read(reinterpret_cast<char*>(bytes.data()), size)) {
    throw Error(path, "read failed");
  }
  return parse(std::move(bytes), path);
}

SafetensorsFile SafetensorsFile::parse(std::vector<uint8_t> bytes, const std::string& origin) {
  SafetensorsFile file;
  file.origin_ = origin;
  file.bytes_ = std::move(bytes);
  const std::size_t size = file.bytes_.size();
  if (size < 8) {
    throw Error(origin, "truncated: " + std::to_string(size) +
                            " bytes, a safetensors file has at least an 8-byte header length");
  }
  const uint64_t header_len = read_le_u64(file.bytes_.data());
  if (header_len > kMaxHeaderBytes || header_len > size - 8) {
    throw Error(origin, "header length " + std::to_string(header_len) + " exceeds the file (" +
                            std::to_string(size) + " bytes): truncated or not a safetensors file");
  }
  const char* header_begin = reinterpret_cast<const char*>(file.bytes_.data() + 8);
  nlohmann::json header;
  try {
    header = nlohmann::json::parse(header_begin, header_begin + header_len);
  } catch (const nlohmann::json::exception& e) {
    throw Error(origin, std::string("header is not valid JSON: ") + e.what());
  }
  if (!header.is_object()) throw Error(origin, "header is not a JSON object");

  const uint8_t* data = file.bytes_.data() + 8 + header_len;
  const uint64_t data_size = size - 8 - header_len;
  for (auto it = header.begin(); it != header.end(); ++it) {
    const std::string& name = it.key();
    const nlohmann::json& entry = it.value();
    if (name == "__metadata__") {
      if (!entry.is_object()) throw Error(origin, "__metadata__ is not a JSON object");
      for (auto m = entry.begin(); m != entry.end(); ++m) {
        if (!m.value().is_string()) {
          throw Error(origin, "__metadata__['" + m.key() + "'] is not a string");
        }
        file.metadata_[m.key()] = m.value().get<std::string>();
      }
      continue;
    }
    const std::string where = origin + ": tensor '" + name + "'";
    if (!entry.is_object() || !entry.contains("dtype") || !entry.contains("shape") ||
        !entry.contains("data_offsets")) {
      throw Error(where, "header entry needs dtype, shape and data_offsets");
    }
    const auto& dtype_json = entry["dtype"];
    const auto& shape_json = entry["shape"];
    const auto& offsets_json = entry["data_offsets"];
    if (!dtype_json.is_string() || !shape_json.is_array() || !offsets_json.is_array() ||
        offsets_json.size() != 2 || !offsets_json[0].is_number_unsigned() ||
        !offsets_json[1].is_number_unsigned()) {
      throw Error(where, "malformed dtype, shape or data_offsets");
    }
    TensorRecord record;
    record.name = name;
    try {
      record.dtype = dtype_from_string(dtype_json.get<std::string>());
    } catch (const Error& e) {
      throw Error(where, e.what());
    }
    // Element count with overflow checks: a lying header must not wrap around to a small size.
    uint64_t numel = 1;
    for (const auto& d : shape_json) {
      if (!d.is_number_unsigned())
        throw Error(where, "shape entries must be non-negative integers");
      const uint64_t dim = d.get<uint64_t>();
      if (dim != 0 && numel > std::numeric_limits<uint64_t>::max() / 8 / dim) {
        throw Error(where, "shape is too large");
      }
      numel *= dim;
      record.shape.push_back(static_cast<int64_t>(dim));
    }
    const uint64_t begin = offsets_json[0].get<uint64_t>();
    const uint64_t end = offsets_json[1].get<uint64_t>();
    const uint64_t expected = numel * dtype_size(record.dtype);
    if (begin > end || end > data_size) {
      throw Error(where, "data_offsets [" + std::to_string(begin) + ", " + std::to_string(end) +
                             ") lie outside the " + std::to_string(data_size) +
                             "-byte data buffer (truncated file?)");
    }
    if (end - begin != expected) {
      throw Error(where, "holds " + std::to_string(end - begin) + " bytes but " +
                             std::string(dtype_name(record.dtype)) + " " + record.shape_string() +
                             " needs " + std::to_string(expected));
    }
    record.data = data + begin;
    record.nbytes = static_cast<std::size_t>(expected);
    file.tensors_.push_back(std::move(record));
  }
  // No two tensors may share bytes (each must be independently meaningful).
  std::vector<std::size_t> order(file.tensors_.size());
  for (std::size_t i = 0; i < order.size(); ++i) order[i] = i;
  std::sort(order.begin(), order.end(), [&](std::size_t a, std::size_t b) {
    return file.tensors_[a].data < file.tensors_[b].data;
  });
  for (std::size_t i = 1; i < order.size(); ++i) {
    const TensorRecord& prev = file.tensors_[order[i - 1]];
    const TensorRecord& cur = file.tensors_[order[i]];
    if (prev.nbytes > 0 && prev.data + prev.nbytes > cur.data) {
      throw Error(origin + ": tensor '" + cur.name + "'",
                  "overlaps the bytes of tensor '" + prev.name + "'");
    }
  }
  std::vector<TensorRecord> sorted;
  sorted.reserve(order.size());
  for (std::size_t i : order) sorted.push_back(std::move(file.tensors_[i]));
  file.tensors_ = std::move(sorted);
  for (std::size_t i = 0; i < file.tensors_.size(); ++i) file.index_[file.tensors_[i].name] = i;
  return file;
}

std::vector<std::string> SafetensorsFile::names() const {
  std::vector<std::string> out;
  out.reserve(tensors_.size());
  for (const auto& t : tensors_) out.push_back(t.name);
  return out;
}

const TensorRecord* SafetensorsFile::find(const std::string& name) const {
  const auto it = index_.find(name);
  return it == index_.end() ? nullptr : &tensors_[it->second];
}

const TensorRecord& SafetensorsFile::require(const std::string& name,
                                             const std::vector<int64_t>& shape) const {
  const TensorRecord* t = find(name);
  TensorRecord expected;
  expected.shape = shape;
  if (t == nullptr) {
    throw Error(origin_ + ": tensor '" + name + "'",
                "missing; expected shape " + expected.shape_string());
  }
  if (t->shape != shape) {
    throw Error(origin_ + ": tensor '" + name + "'",
                "has shape " + t->shape_string() + ", expected " + expected.shape_string());
  }
  return *t;
}

std::vector<float> SafetensorsFile::to_float(const TensorRecord& t) const {
  const std::size_t n = static_cast<std::size_t>(t.numel());
  const std::size_t step = dtype_size(t.dtype);
  std::vector<float> out(n);
  const uint8_t* p = t.data;
  for (std::size_t i = 0; i < n; ++i, p += step) {
    switch (t.dtype) {
      case DType::kF32:
        out[i] = load_le<float>(p);
        break;
      case DType::kF64:
        out[i] = static_cast<float>(load_le<double>(p));
        break;
      case DType::kF16:
        out[i] = half_to_float(load_le<uint16_t>(p));
        break;
      case DType::kBF16: {
        const uint32_t bits = static_cast<uint32_t>(load_le<uint16_t>(p)) << 16;
        std::memcpy(&out[i], &bits, sizeof bits);
        break;
      }
      case DType::kI64:
        out[i] = static_cast<float>(load_le<int64_t>(p));
        break;
      case DType::kI32:
        out[i] = static_cast<float>(load_le<int32_t>(p));
        break;
      case DType::kI16:
        out[i] = static_cast<float>(load_le<int16_t>(p));
        break;
      case DType::kI8:
        out[i] = static_cast<float>(load_le<int8_t>(p));
        break;
      case DType::kU8:
        out[i] = static_cast<float>(*p);
        break;
      case DType::kBool:
        out[i] = *p ? 1.0f : 0.0f;
        break;
    }
  }
  return out;
}

std::vector<float> SafetensorsFile::read_float(const std::string& name,
                                               const std::vector<int64_t>& shape) const {
  return to_float(require(name, shape));
}

}  // namespace jfd3
