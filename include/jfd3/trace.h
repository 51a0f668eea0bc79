// Optional capture of module-boundary tensors, for the parity tests against the PyTorch reference.
//
// Modules take a `Trace*` that is null in the frame loop (no cost beyond a branch) and, in tests,
// collects copies under the reference's trace names (jfd3_spec.md §6; training/jfd3/golden.py):
// "fdd.F3", "backbone.stem", "fsgm.hf", "enc.P4", "dec.layer0.t", ...
#pragma once

#include <map>
#include <string>

#include "jfd3/tensor.h"

namespace jfd3 {

using Trace = std::map<std::string, Tensor>;

// Takes the name as a C string so that the untraced frame loop builds no std::string (names over
// 15 characters would otherwise allocate on every call).
inline void trace_put(Trace* trace, const char* name, ConstTensorView value) {
  if (trace == nullptr) return;
  Tensor& slot = (*trace)[name];
  slot.reshape(value.shape());
  std::copy(value.data(), value.data() + value.numel(), slot.data());
}

// For names built at run time (only ever called when tracing).
inline void trace_put(Trace* trace, const std::string& name, ConstTensorView value) {
  trace_put(trace, name.c_str(), value);
}

}  // namespace jfd3
