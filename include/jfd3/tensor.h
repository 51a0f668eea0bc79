// The engine's tensor: float32, dense, row-major, batch-free (the Detector runs one frame).
//
// Layouts used throughout the engine (fixed once, never converted per op):
//   feature maps  [C, H, W]   (NCHW with N = 1 dropped)
//   token tables  [T, D]      (memory, queries; one row per token)
// `Tensor` owns its storage (64-byte aligned); `TensorView` / `ConstTensorView` borrow.
// reshape() reuses the existing allocation when it is large enough, which is how modules keep the
// frame loop free of heap allocations once a size has been seen.
#pragma once

#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <initializer_list>
#include <memory>
#include <string>
#include <vector>

namespace jfd3 {

class ConstTensorView;

// Up to 4 dimensions, row-major.
struct Shape {
  int rank = 0;
  int64_t dims[4] = {0, 0, 0, 0};

  Shape() = default;
  Shape(std::initializer_list<int64_t> d);
  explicit Shape(const std::vector<int64_t>& d);

  int64_t operator[](int i) const { return dims[i]; }
  int64_t numel() const;
  bool operator==(const Shape& o) const;
  bool operator!=(const Shape& o) const { return !(*this == o); }
  std::string str() const;  // "[16, 128, 160]"
  std::vector<int64_t> vec() const { return std::vector<int64_t>(dims, dims + rank); }
};

class TensorView {
 public:
  TensorView() = default;
  TensorView(float* data, Shape shape) : data_(data), shape_(shape) {}

  float* data() const { return data_; }
  const Shape& shape() const { return shape_; }
  int64_t dim(int i) const { return shape_.dims[i]; }
  int rank() const { return shape_.rank; }
  int64_t numel() const { return shape_.numel(); }
  float& operator[](int64_t i) const { return data_[i]; }
  // Channel c of a [C, H, W] map as a contiguous H*W plane.
  float* plane(int64_t c) const { return data_ + c * shape_.dims[1] * shape_.dims[2]; }
  // Row t of a [T, D] table.
  float* row(int64_t t) const { return data_ + t * shape_.dims[1]; }

 private:
  float* data_ = nullptr;
  Shape shape_;
};

class ConstTensorView {
 public:
  ConstTensorView() = default;
  ConstTensorView(const float* data, Shape shape) : data_(data), shape_(shape) {}
  ConstTensorView(const TensorView& v) : data_(v.data()), shape_(v.shape()) {}  // NOLINT

  const float* data() const { return data_; }
  const Shape& shape() const { return shape_; }
  int64_t dim(int i) const { return shape_.dims[i]; }
  int rank() const { return shape_.rank; }
  int64_t numel() const { return shape_.numel(); }
  float operator[](int64_t i) const { return data_[i]; }
  const float* plane(int64_t c) const { return data_ + c * shape_.dims[1] * shape_.dims[2]; }
  const float* row(int64_t t) const { return data_ + t * shape_.dims[1]; }

 private:
  const float* data_ = nullptr;
  Shape shape_;
};

class Tensor {
 public:
  Tensor() = default;
  explicit Tensor(Shape shape) { reshape(shape); }
  Tensor(Shape shape, const std::vector<float>& values);

  Tensor(Tensor&&) noexcept = default;
  Tensor& operator=(Tensor&&) noexcept = default;
  Tensor(const Tensor& other);
  Tensor& operator=(const Tensor& other);

  // Sets the shape; reallocates only when the current capacity is too small. Contents are
  // unspecified afterwards (not zeroed).
  void reshape(Shape shape);
  void fill(float value);
  // Views `capacity` floats of storage owned elsewhere (a Workspace's) instead of owning its
  // own; reshape() within that capacity keeps the view, beyond it allocates storage of its own.
  void borrow(float* data, Shape shape, std::size_t capacity);
  bool owns_storage() const { return data_.get_deleter().owned; }

  float* data() { return data_.get(); }
  const float* data() const { return data_.get(); }
  const Shape& shape() const { return shape_; }
  int64_t dim(int i) const { return shape_.dims[i]; }
  int rank() const { return shape_.rank; }
  int64_t numel() const { return shape_.numel(); }
  std::size_t capacity() const { return capacity_; }
  float& operator[](int64_t i) { return data_.get()[i]; }
  float operator[](int64_t i) const { return data_.get()[i]; }

  TensorView view() { return TensorView(data(), shape_); }
  ConstTensorView view() const { return ConstTensorView(data(), shape_); }
  operator TensorView() { return view(); }             // NOLINT
  operator ConstTensorView() const { return view(); }  // NOLINT

 private:
  struct FreeDeleter {
    // A constructor rather than a member initializer: the latter would make the deleter
    // incomplete for unique_ptr's default constructor inside Tensor (a C++ rule).
    FreeDeleter() noexcept : owned(true) {}
    bool owned;
    void operator()(float* p) const {
      if (owned) std::free(p);
    }
  };
  std::unique_ptr<float[], FreeDeleter> data_;
  std::size_t capacity_ = 0;
  Shape shape_;
};

// Channels [c0, c0 + n) of a [C, H, W] map: contiguous planes, so a plain view. This is how
// producers write their part of a concatenation in place.
inline TensorView channels(Tensor& t, int64_t c0, int64_t n) {
  return TensorView(t.data() + c0 * t.dim(1) * t.dim(2), Shape{n, t.dim(1), t.dim(2)});
}
inline TensorView channels(const TensorView& t, int64_t c0, int64_t n) {
  return TensorView(t.data() + c0 * t.dim(1) * t.dim(2), Shape{n, t.dim(1), t.dim(2)});
}

}  // namespace jfd3
