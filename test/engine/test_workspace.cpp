// Workspace: tensors of one module get disjoint storage, the next module's region starts over the
// same memory, the arena is as large as the largest region, and borrowed storage is never freed by
// the tensor (a double free would abort under the allocator's checks). Also how a Tensor without
// storage copies.
#include <gtest/gtest.h>

#include <cstdint>

#include "jfd3/workspace.h"

namespace {

using jfd3::Shape;
using jfd3::Tensor;
using jfd3::Workspace;

bool disjoint(const Tensor& a, const Tensor& b) {
  return a.data() + a.numel() <= b.data() || b.data() + b.numel() <= a.data();
}

// A weight released after packing (Conv2d, Linear) is a default Tensor: rank 0, no storage. The
// layers holding one are copied (MultiheadAttention copies its LinearWeights), and such a copy
// used to read one float from a null pointer.
TEST(Tensor, CopiesWithoutStorageAsWithoutStorage) {
  const Tensor empty;
  const Tensor copy = empty;
  EXPECT_EQ(copy.data(), nullptr);
  EXPECT_EQ(copy.rank(), 0);
  Tensor full(Shape{2, 3});
  full.fill(1.5f);
  full = empty;
  EXPECT_EQ(full.data(), nullptr);
  EXPECT_EQ(full.rank(), 0);
  full = Tensor(Shape{4});
  full.fill(2.0f);
  const Tensor again = full;
  ASSERT_EQ(again.shape(), (Shape{4}));
  EXPECT_NE(again.data(), full.data());
  EXPECT_EQ(again[3], 2.0f);
}

TEST(Workspace, ModulesShareOneArenaSizedByTheLargest) {
  Workspace ws;
  Tensor a1, a2, b1;
  ws.reset();
  ws.next_module();
  ws.place(a1, Shape{3, 10, 10});
  ws.place(a2, Shape{5});
  ws.next_module();
  ws.place(b1, Shape{2, 100});
  EXPECT_EQ(a1.shape(), (Shape{3, 10, 10})) << "the shape is set at once";
  ws.commit();
  ASSERT_NE(a1.data(), nullptr);
  EXPECT_TRUE(disjoint(a1, a2)) << "one module's tensors do not overlap";
  EXPECT_EQ(a1.data(), b1.data()) << "the next module starts at offset 0";
  EXPECT_FALSE(a1.owns_storage());
  EXPECT_EQ(reinterpret_cast<std::uintptr_t>(a2.data()) % 64, 0u);
  // max(300 + 5 rounded to 16-float lines, 200) floats, not the sum.
  EXPECT_GE(ws.bytes(), (304 + 16) * 4);
  EXPECT_LT(ws.bytes(), (304 + 16 + 200) * 4);
  for (int64_t i = 0; i < a1.numel(); ++i) a1[i] = 1.0f;
  for (int64_t i = 0; i < a2.numel(); ++i) a2[i] = 2.0f;
  EXPECT_EQ(a1[a1.numel() - 1], 1.0f);

  // Within its capacity a borrowed tensor keeps the view; beyond it, it owns new storage.
  float* view = a2.data();
  a2.reshape(Shape{4});
  EXPECT_EQ(a2.data(), view);
  a2.reshape(Shape{1000});
  EXPECT_NE(a2.data(), view);
  EXPECT_TRUE(a2.owns_storage());
}

TEST(Workspace, ResetForANewSizeReusesOrGrowsTheStorage) {
  Workspace ws;
  Tensor t;
  ws.reset();
  ws.next_module();
  ws.place(t, Shape{1000});
  ws.commit();
  const int64_t first = ws.bytes();
  ws.reset();
  ws.next_module();
  ws.place(t, Shape{10});
  ws.commit();
  EXPECT_EQ(ws.bytes(), first) << "a smaller size keeps the storage";
  ws.reset();
  ws.next_module();
  ws.place(t, Shape{5000});
  ws.commit();
  EXPECT_GE(ws.bytes(), 5000 * 4);
  t[4999] = 3.0f;
}

}  // namespace
