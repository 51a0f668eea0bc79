#include "jfd3_ros/latency_stats.h"

#include <algorithm>
#include <cmath>
#include <cstdio>

namespace jfd3_ros {

RollingWindow::RollingWindow(std::size_t capacity) : capacity_(std::max<std::size_t>(capacity, 1)) {
  values_.reserve(capacity_);
  scratch_.reserve(capacity_);
}

void RollingWindow::add(double value) {
  if (values_.size() < capacity_) {
    values_.push_back(value);
    return;
  }
  values_[next_] = value;
  next_ = (next_ + 1) % capacity_;
}

void RollingWindow::clear() {
  values_.clear();
  next_ = 0;
}

std::vector<double> RollingWindow::ordered() const {
  if (values_.size() < capacity_) return values_;
  std::vector<double> out;
  out.reserve(values_.size());
  for (std::size_t i = 0; i < values_.size(); ++i) out.push_back(values_[(next_ + i) % capacity_]);
  return out;
}

void RollingWindow::set_capacity(std::size_t capacity) {
  capacity = std::max<std::size_t>(capacity, 1);
  std::vector<double> keep = ordered();
  if (keep.size() > capacity) keep.erase(keep.begin(), keep.end() - capacity);
  capacity_ = capacity;
  values_ = std::move(keep);
  values_.reserve(capacity_);
  next_ = 0;
}

double RollingWindow::quantile(double q) const {
  if (values_.empty()) return 0.0;
  q = std::min(1.0, std::max(0.0, q));
  const std::size_t n = values_.size();
  const std::size_t rank = std::max<std::size_t>(1, static_cast<std::size_t>(std::ceil(q * n)));
  scratch_.assign(values_.begin(), values_.end());
  std::nth_element(scratch_.begin(), scratch_.begin() + (rank - 1), scratch_.end());
  return scratch_[rank - 1];
}

WindowSummary RollingWindow::summary() const {
  WindowSummary s;
  s.count = values_.size();
  if (s.count == 0) return s;
  s.p50 = quantile(0.50);
  s.p95 = quantile(0.95);
  s.max = *std::max_element(values_.begin(), values_.end());
  return s;
}

std::string format_summary(const WindowSummary& s, const char* unit) {
  if (s.count == 0) return "no samples yet";
  char buf[128];
  std::snprintf(buf, sizeof(buf), "p50 %.1f / p95 %.1f / max %.1f %s (n=%zu)", s.p50, s.p95, s.max,
                unit, s.count);
  return buf;
}

}  // namespace jfd3_ros
