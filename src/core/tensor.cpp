#include "jfd3/tensor.h"

#include <algorithm>
#include <cstring>
#include <new>
#include <sstream>

#include "jfd3/error.h"

namespace jfd3 {

// Without a temporary vector: Shape{c, h, w} is built in forward() passes that must not allocate.
Shape::Shape(std::initializer_list<int64_t> d) {
  if (d.size() > 4) throw Error("Shape", "at most 4 dimensions, got " + std::to_string(d.size()));
  for (int64_t v : d) {
    if (v < 0) throw Error("Shape", "negative dimension " + std::to_string(v));
    dims[rank++] = v;
  }
}

Shape::Shape(const std::vector<int64_t>& d) {
  if (d.size() > 4) throw Error("Shape", "at most 4 dimensions, got " + std::to_string(d.size()));
  rank = static_cast<int>(d.size());
  for (int i = 0; i < rank; ++i) {
    if (d[i] < 0) throw Error("Shape", "negative dimension " + std::to_string(d[i]));
    dims[i] = d[i];
  }
}

int64_t Shape::numel() const {
  int64_t n = 1;
  for (int i = 0; i < rank; ++i) n *= dims[i];
  return n;
}

bool Shape::operator==(const Shape& o) const {
  if (rank != o.rank) return false;
  for (int i = 0; i < rank; ++i) {
    if (dims[i] != o.dims[i]) return false;
  }
  return true;
}

std::string Shape::str() const {
  std::ostringstream out;
  out << '[';
  for (int i = 0; i < rank; ++i) out << (i ? ", " : "") << dims[i];
  out << ']';
  return out.str();
}

Tensor::Tensor(Shape shape, const std::vector<float>& values) {
  reshape(shape);
  if (static_cast<int64_t>(values.size()) != numel()) {
    throw Error("Tensor", std::to_string(values.size()) + " values for shape " + shape.str());
  }
  std::copy(values.begin(), values.end(), data());
}

Tensor::Tensor(const Tensor& other) { *this = other; }

Tensor& Tensor::operator=(const Tensor& other) {
  if (this == &other) return *this;
  if (other.data() == nullptr) {
    // A tensor without storage (default-made, or a weight released after packing) copies as one:
    // its rank-0 shape counts one element, which is not there to copy.
    data_.reset();
    capacity_ = 0;
    shape_ = other.shape_;
    return *this;
  }
  reshape(other.shape_);
  if (numel()) std::memcpy(data(), other.data(), numel() * sizeof(float));
  return *this;
}

void Tensor::reshape(Shape shape) {
  const std::size_t n = static_cast<std::size_t>(shape.numel());
  if (n > capacity_) {
    // 64-byte alignment for AVX-512 loads; the size is rounded up as aligned_alloc requires.
    const std::size_t bytes = (n * sizeof(float) + 63) / 64 * 64;
    float* p = static_cast<float*>(std::aligned_alloc(64, bytes));
    if (p == nullptr) throw std::bad_alloc();
    data_.reset(p);
    data_.get_deleter().owned = true;
    capacity_ = bytes / sizeof(float);
  }
  shape_ = shape;
}

void Tensor::borrow(float* data, Shape shape, std::size_t capacity) {
  data_.reset(data);
  data_.get_deleter().owned = false;
  capacity_ = capacity;
  shape_ = shape;
}

void Tensor::fill(float value) { std::fill(data(), data() + numel(), value); }

}  // namespace jfd3
