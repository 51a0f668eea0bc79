// The one exception type of the jfd3 engine.
//
// Every error that crosses the engine's API boundary is a jfd3::Error whose message says what was
// wrong and what was expected, prefixed by where (a file, a tensor name, a module path), so that a
// caller such as the nodelet can log it verbatim.
#pragma once

#include <stdexcept>
#include <string>

namespace jfd3 {

class Error : public std::runtime_error {
 public:
  // `where` names the object at fault (a file path, "decoder.layers.0", a tensor key);
  // `what` says what is wrong and what was expected.
  Error(const std::string& where, const std::string& what)
      : std::runtime_error(where.empty() ? what : where + ": " + what), where_(where) {}

  const std::string& where() const { return where_; }

 private:
  std::string where_;
};

}  // namespace jfd3
