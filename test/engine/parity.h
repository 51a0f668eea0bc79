// Helpers for the parity tests of the engine against the PyTorch reference's golden tensors.
//
// The golden files are written at build time by training/jfd3/golden.py into JFD3_GOLDEN_DIR:
//   reference_model.safetensors  the fixed-seed reference weights
//   golden_128x160.safetensors, golden_512x640.safetensors: "input" [1,3,H,W] and every traced
//   module-boundary tensor with its batch dimension of 1 (e.g. "backbone.C4" [1,512,H/16,W/16]).
// golden() drops that leading batch dimension, so tensors come back in the engine's layouts:
// maps [C,H,W], token tables [T,D].
#pragma once

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

#include "jfd3/safetensors.h"
#include "jfd3/tensor.h"

namespace jfd3 {
namespace testing {

inline std::string golden_path(const std::string& file) {
  return std::string(JFD3_GOLDEN_DIR) + "/" + file;
}

// Loaded once per process and kept: the 640×512 file is ~40 MB.
inline const SafetensorsFile& reference_weights() {
  static const SafetensorsFile file =
      SafetensorsFile::load(golden_path("reference_model.safetensors"));
  return file;
}

// "128x160" or "512x640".
inline const SafetensorsFile& golden_file(const std::string& size) {
  static const SafetensorsFile small =
      SafetensorsFile::load(golden_path("golden_128x160.safetensors"));
  static const SafetensorsFile large =
      SafetensorsFile::load(golden_path("golden_512x640.safetensors"));
  return size == "128x160" ? small : large;
}

// The golden tensor `name` at `size`, batch dimension dropped, as float.
inline Tensor golden(const std::string& size, const std::string& name) {
  const SafetensorsFile& f = golden_file(size);
  const TensorRecord* t = f.find(name);
  if (t == nullptr) throw std::runtime_error("golden " + size + " has no tensor '" + name + "'");
  std::vector<int64_t> shape = t->shape;
  if (!shape.empty() && shape[0] == 1) shape.erase(shape.begin());
  return Tensor(Shape(shape), f.to_float(*t));
}

// max |diff| / max |expected|: the figure the parity tests report (their assertions use
// near_golden below).
inline double relative_error(const Tensor& expected, ConstTensorView actual) {
  double scale = 0.0, worst = 0.0;
  for (int64_t i = 0; i < expected.numel(); ++i) {
    scale = std::max(scale, std::fabs(double(expected[i])));
    worst = std::max(worst, std::fabs(double(actual[i]) - double(expected[i])));
  }
  return worst / std::max(scale, 1e-30);
}

// Every element within rel_tol · max|expected| (the tensor's scale) of the golden value.
inline ::testing::AssertionResult near_golden(const Tensor& expected, ConstTensorView actual,
                                              double rel_tol = 1e-4) {
  if (expected.shape() != actual.shape()) {
    return ::testing::AssertionFailure()
           << "shape " << actual.shape().str() << ", expected " << expected.shape().str();
  }
  double scale = 0.0;
  for (int64_t i = 0; i < expected.numel(); ++i)
    scale = std::max(scale, std::fabs(double(expected[i])));
  const double tol = rel_tol * std::max(scale, 1e-6);
  double worst = 0.0;
  int64_t worst_i = 0;
  for (int64_t i = 0; i < expected.numel(); ++i) {
    const double d = std::fabs(double(actual[i]) - double(expected[i]));
    if (!(d <= worst)) {  // also catches NaN
      worst = std::isnan(d) ? INFINITY : d;
      worst_i = i;
    }
  }
  if (worst <= tol) return ::testing::AssertionSuccess();
  return ::testing::AssertionFailure()
         << "max |diff| " << worst << " at flat index " << worst_i << " (got " << actual[worst_i]
         << ", expected " << expected[worst_i] << "), tolerance " << tol << " = " << rel_tol
         << " x scale " << scale;
}

}  // namespace testing
}  // namespace jfd3
