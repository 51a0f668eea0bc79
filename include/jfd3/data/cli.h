// Command-line parsing shared by the data tools: a cursor over argv that reads flag values with
// messages naming the flag ("--step: expected an integer, got 'x'").
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace jfd3 {
namespace data {

// Thrown for a command-line mistake; the tools print the message and their usage, exit 2.
struct UsageError {
  std::string message;
};

class ArgCursor {
 public:
  ArgCursor(int argc, char** argv) : args_(argv + 1, argv + argc) {}
  bool done() const { return pos_ >= args_.size(); }
  const std::string& peek() const { return args_[pos_]; }
  std::string take() { return args_[pos_++]; }
  // The value after `flag` (already taken).
  std::string value(const std::string& flag);
  double number(const std::string& flag);
  int64_t integer(const std::string& flag);
  // The whole command line, quoted where needed (for the record).
  std::string command_line(const std::string& program) const;

 private:
  std::vector<std::string> args_;
  size_t pos_ = 0;
};

// "a,b,c" -> {a, b, c}; "@FILE" -> the lines of FILE (blank lines and '#' comments skipped).
std::vector<std::string> split_list(const std::string& text, const std::string& flag);

}  // namespace data
}  // namespace jfd3
