#include "jfd3/workspace.h"

#include <algorithm>

namespace jfd3 {
namespace {

constexpr std::size_t kAlignFloats = 16;  // 64 bytes, as Tensor's own allocations

std::size_t round_up(std::size_t n) { return (n + kAlignFloats - 1) / kAlignFloats * kAlignFloats; }

}  // namespace

void Workspace::reset() {
  placements_.clear();
  offset_ = 0;
  needed_ = 0;
}

void Workspace::next_module() { offset_ = 0; }

void Workspace::place(Tensor& t, Shape shape) {
  const std::size_t n = static_cast<std::size_t>(shape.numel());
  placements_.push_back(Placement{&t, offset_, shape});
  offset_ += round_up(n);
  needed_ = std::max(needed_, offset_);
  t.borrow(nullptr, shape, 0);  // the shape now, the storage at commit()
}

void Workspace::commit() {
  if (needed_ > capacity_) {
    storage_ = Tensor();  // free the old storage before allocating the larger one
    storage_.reshape(Shape{static_cast<int64_t>(needed_)});
    capacity_ = storage_.capacity();
  }
  for (const Placement& p : placements_) {
    p.tensor->borrow(storage_.data() + p.offset, p.shape, round_up(p.shape.numel()));
  }
}

}  // namespace jfd3
