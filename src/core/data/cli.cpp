#include "jfd3/data/cli.h"

#include <cmath>
#include <fstream>
#include <sstream>

namespace jfd3 {
namespace data {

std::string ArgCursor::value(const std::string& flag) {
  if (done()) throw UsageError{flag + ": needs a value"};
  return take();
}

double ArgCursor::number(const std::string& flag) {
  const std::string v = value(flag);
  try {
    size_t used = 0;
    const double d = std::stod(v, &used);
    if (used == v.size() && std::isfinite(d)) return d;
  } catch (const std::exception&) {
  }
  throw UsageError{flag + ": expected a number, got '" + v + "'"};
}

int64_t ArgCursor::integer(const std::string& flag) {
  const std::string v = value(flag);
  try {
    size_t used = 0;
    const long long i = std::stoll(v, &used);
    if (used == v.size()) return i;
  } catch (const std::exception&) {
  }
  throw UsageError{flag + ": expected an integer, got '" + v + "'"};
}

std::string ArgCursor::command_line(const std::string& program) const {
  std::string out = program;
  for (const std::string& a : args_) {
    const bool plain = !a.empty() && a.find_first_of(" \t\"'\\$") == std::string::npos;
    out += " " + (plain ? a : "'" + a + "'");
  }
  return out;
}

std::vector<std::string> split_list(const std::string& text, const std::string& flag) {
  std::vector<std::string> out;
  if (!text.empty() && text[0] == '@') {
    std::ifstream in(text.substr(1));
    if (!in) throw UsageError{flag + ": cannot read list file " + text.substr(1)};
    std::string line;
    while (std::getline(in, line)) {
      const size_t hash = line.find('#');
      if (hash != std::string::npos) line.resize(hash);
      const size_t b = line.find_first_not_of(" \t\r");
      if (b == std::string::npos) continue;
      const size_t e = line.find_last_not_of(" \t\r");
      out.push_back(line.substr(b, e - b + 1));
    }
    return out;
  }
  std::stringstream ss(text);
  std::string item;
  while (std::getline(ss, item, ',')) {
    if (!item.empty()) out.push_back(item);
  }
  return out;
}

}  // namespace data
}  // namespace jfd3
