// libFuzzer target: the weight loader, jfd3::SafetensorsFile::parse (src/core/safetensors.cpp).
//
// Input: either a whole safetensors file (8-byte little-endian header length, JSON header, data),
// or, when it starts with '{', a JSON header optionally followed by a NUL byte and the data
// buffer: the target writes the length field itself, so that mutations of the JSON are not
// wasted on an inconsistent length.
// On success every tensor is read back (to_float reads each byte of its claimed range: a range
// outside the file is an ASan report) and the record invariants are checked.
#include <cstring>
#include <string>
#include <vector>

#include "fuzz_common.h"
#include "jfd3/error.h"
#include "jfd3/safetensors.h"

namespace {

std::vector<uint8_t> as_file(const uint8_t* data, size_t size) {
  if (size == 0 || data[0] != '{') return std::vector<uint8_t>(data, data + size);
  const uint8_t* nul = static_cast<const uint8_t*>(std::memchr(data, 0, size));
  const size_t header_len = nul ? static_cast<size_t>(nul - data) : size;
  std::vector<uint8_t> file(8);
  for (int i = 0; i < 8; ++i) file[i] = static_cast<uint8_t>(uint64_t{header_len} >> (8 * i));
  file.insert(file.end(), data, data + header_len);
  if (nul) file.insert(file.end(), nul + 1, data + size);
  return file;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  std::vector<uint8_t> bytes = as_file(data, size);
  const size_t file_size = bytes.size();
  try {
    const jfd3::SafetensorsFile file = jfd3::SafetensorsFile::parse(std::move(bytes), "fuzz");
    size_t total = 0;
    for (const std::string& name : file.names()) {
      const jfd3::TensorRecord* t = file.find(name);
      FUZZ_CHECK(t != nullptr && t->name == name);
      int64_t numel = 1;
      for (int64_t d : t->shape) {
        FUZZ_CHECK(d >= 0);  // a dimension the header gave must not come back negative
        numel *= d;
      }
      FUZZ_CHECK(numel == t->numel());
      FUZZ_CHECK(t->nbytes == static_cast<size_t>(numel) * jfd3::dtype_size(t->dtype));
      total += t->nbytes;
      FUZZ_CHECK(total <= file_size);  // non-overlapping ranges inside the file
      const std::vector<float> values = file.to_float(*t);
      FUZZ_CHECK(values.size() == static_cast<size_t>(numel));
      FUZZ_CHECK(&file.require(name, t->shape) == t);
      (void)t->shape_string();
    }
    try {
      file.require("missing.tensor", {1});
      FUZZ_CHECK(file.contains("missing.tensor"));
    } catch (const jfd3::Error&) {
    }
  } catch (const jfd3::Error&) {
    // refused with the documented exception: fine
  }
  return 0;
}
