// Helpers shared by the libFuzzer targets of fuzz/ (see fuzz/README.md).
//
// Policy of every target: the code under test may refuse an input only with its documented
// exception type (jfd3::Error; jfd3_ros::FrameError for the frame path), which the target
// catches. Anything else (another exception type, a crash, a sanitizer report, a leak, a broken
// invariant checked with FUZZ_CHECK) ends the run and is a bug.
#pragma once

#include <unistd.h>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>

// A broken invariant: print it and abort, so that libFuzzer records the input as a crash.
#define FUZZ_CHECK(cond)                                                                  \
  do {                                                                                    \
    if (!(cond)) {                                                                        \
      std::fprintf(stderr, "FUZZ_CHECK failed: %s (%s:%d)\n", #cond, __FILE__, __LINE__); \
      std::abort();                                                                       \
    }                                                                                     \
  } while (0)

namespace jfd3_fuzz {

// A private folder for the file-based readers (read_coco_gt, the label reader, model load):
// $TMPDIR/jfd3_fuzz.<pid>, created on first use and removed at exit.
inline const std::string& scratch_dir() {
  // Never destroyed: the atexit handler below runs after static destructors would have.
  static const std::string* const dir = [] {
    const char* tmp = std::getenv("TMPDIR");
    auto* d = new std::string(std::string(tmp && *tmp ? tmp : "/tmp") + "/jfd3_fuzz." +
                              std::to_string(::getpid()));
    std::filesystem::create_directories(*d);
    std::atexit([] {
      std::error_code ec;
      std::filesystem::remove_all(scratch_dir(), ec);
    });
    return d;
  }();
  return *dir;
}

// Writes `data` to scratch_dir()/name (overwriting) and returns the path.
inline std::string write_scratch(const std::string& name, const uint8_t* data, size_t size) {
  const std::string path = scratch_dir() + "/" + name;
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(reinterpret_cast<const char*>(data), static_cast<std::streamsize>(size));
  out.close();
  FUZZ_CHECK(out.good());
  return path;
}

}  // namespace jfd3_fuzz
