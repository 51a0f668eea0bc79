// libFuzzer target: jfd3::Jfd3Model::load (src/core/model.cpp) on an arbitrary file: the
// safetensors container, then the jfd3 metadata (format, arch, num_classes, class_names,
// input_size, activation, hpf, trained_on) and the first tensor checks of the graph.
//
// Input: a whole model file, or, when it starts with '{', a JSON header optionally followed by
// a NUL byte and the data buffer (the target writes the 8-byte length), as in fuzz_safetensors.
// A complete model is far too large to mutate usefully; this target is about the metadata and
// the loader's refusals, which come before any module reads its weights.
// The only accepted way to refuse is jfd3::Error (DESIGN.md "Errors"): a file with a bad
// header must give the user a message naming the file, not a JSON library exception.
#include <cstring>
#include <string>
#include <vector>

#include "fuzz_common.h"
#include "jfd3/error.h"
#include "jfd3/model.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  std::vector<uint8_t> file;
  if (size > 0 && data[0] == '{') {
    const uint8_t* nul = static_cast<const uint8_t*>(std::memchr(data, 0, size));
    const size_t header_len = nul ? static_cast<size_t>(nul - data) : size;
    for (int i = 0; i < 8; ++i)
      file.push_back(static_cast<uint8_t>(uint64_t{header_len} >> (8 * i)));
    file.insert(file.end(), data, data + header_len);
    if (nul) file.insert(file.end(), nul + 1, data + size);
  } else {
    file.assign(data, data + size);
  }
  const std::string path = jfd3_fuzz::write_scratch("model.safetensors", file.data(), file.size());
  try {
    jfd3::Jfd3Model model = jfd3::Jfd3Model::load(path);
    const jfd3::ModelInfo& info = model.info();
    FUZZ_CHECK(static_cast<int64_t>(info.class_names.size()) == info.num_classes);
  } catch (const jfd3::Error& e) {
    FUZZ_CHECK(std::string(e.what()).find(path) != std::string::npos);  // names the file
  }
  return 0;
}
