// One scratch arena per input size, shared by the model's modules.
//
// Each module's per-frame scratch (the UNet's full-resolution maps, the stem's, FSGM's, the
// backbone blocks' concatenation buffers) is only alive while that module runs, and the modules
// run one after another. So instead of every module owning its buffers (their sum stayed
// resident), each module places them in its region of one Workspace, and every region starts at
// offset 0: the arena is as large as the largest module's scratch, not the sum of all of them.
//
//   ws.reset();                                  // new input size
//   ws.next_module(); fdd.prepare(h, w, &ws);    // fdd places its tensors
//   ws.next_module(); stem.prepare(h, w, &ws);   // reuses fdd's memory
//   ws.commit();                                 // allocates once, points the tensors at it
//
// Rules for a module: only scratch whose contents do not have to survive the module's forward()
// may be placed (no tables built in prepare(), no outputs read by a later module). Placed tensors
// have their shape at once but storage only after commit(). A module prepared without a
// Workspace (nullptr, as the module tests do) owns its buffers as before.
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

#include "jfd3/tensor.h"

namespace jfd3 {

class Workspace {
 public:
  Workspace() = default;
  Workspace(const Workspace&) = delete;
  Workspace& operator=(const Workspace&) = delete;

  // Forgets every placement (the storage is kept and reused if large enough).
  void reset();
  // Starts the next module's region, at offset 0 again.
  void next_module();
  // Reserves storage for `shape` in the current region and gives t that shape now.
  void place(Tensor& t, Shape shape);
  // Grows the storage to the largest region if needed and points every placed tensor at it.
  void commit();

  int64_t bytes() const { return static_cast<int64_t>(capacity_ * sizeof(float)); }

 private:
  struct Placement {
    Tensor* tensor;
    std::size_t offset;  // floats
    Shape shape;
  };
  std::vector<Placement> placements_;
  std::size_t offset_ = 0;  // in the current region
  std::size_t needed_ = 0;  // the largest region so far
  Tensor storage_;
  std::size_t capacity_ = 0;
};

// Places t in ws when given, else sizes t's own storage (the module tests' path).
inline void place_or_reshape(Workspace* ws, Tensor& t, Shape shape) {
  if (ws != nullptr) {
    ws->place(t, shape);
  } else {
    t.reshape(shape);
  }
}

}  // namespace jfd3
