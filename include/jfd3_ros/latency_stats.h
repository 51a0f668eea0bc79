// Rolling windows of timings for the diagnostics (p50 / p95 / max over the last N frames).
//
// Quantiles are nearest-rank: the q-quantile of n samples is the ceil(q * n)-th smallest (the
// smallest for q = 0), so p50/p95 are always values that were actually measured. A window holds
// at most `capacity` samples; the oldest is overwritten. Not thread-safe: the nodelet guards its
// windows with its statistics mutex.
#pragma once

#include <cstddef>
#include <string>
#include <vector>

namespace jfd3_ros {

struct WindowSummary {
  std::size_t count = 0;  // samples in the window (0: the other fields are 0)
  double p50 = 0, p95 = 0, max = 0;
};

class RollingWindow {
 public:
  explicit RollingWindow(std::size_t capacity = 100);

  void add(double value);
  void clear();
  void set_capacity(std::size_t capacity);  // keeps the newest samples that fit
  std::size_t size() const { return values_.size(); }
  std::size_t capacity() const { return capacity_; }

  double quantile(double q) const;  // q in [0, 1]; 0 for an empty window
  WindowSummary summary() const;

 private:
  std::vector<double> ordered() const;  // the samples, oldest first

  std::size_t capacity_;
  std::size_t next_ = 0;  // where the next sample goes once the window is full
  std::vector<double> values_;
  mutable std::vector<double> scratch_;
};

// "p50 12.3 / p95 20.1 / max 25.0 ms (n=100)", the diagnostics' one-line form.
std::string format_summary(const WindowSummary& s, const char* unit = "ms");

}  // namespace jfd3_ros
