#include "jfd3/data/json_io.h"

#include <unistd.h>

#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>

#include <opencv2/imgcodecs.hpp>

#include "jfd3/error.h"

namespace jfd3 {
namespace data {
namespace fs = std::filesystem;

namespace {

// Rewrites the bare tokens NaN, Infinity and -Infinity (outside strings) as JSON strings. Only
// the token positions change; line numbers of later syntax errors stay right.
std::string quote_non_finite_tokens(const std::string& text) {
  static const char* const kTokens[] = {"-Infinity", "Infinity", "NaN"};
  std::string out;
  out.reserve(text.size());
  bool in_string = false;
  for (size_t i = 0; i < text.size(); ++i) {
    const char c = text[i];
    if (in_string) {
      out.push_back(c);
      if (c == '\\' && i + 1 < text.size()) {
        out.push_back(text[++i]);
      } else if (c == '"') {
        in_string = false;
      }
      continue;
    }
    if (c == '"') {
      in_string = true;
      out.push_back(c);
      continue;
    }
    bool replaced = false;
    for (const char* token : kTokens) {
      const size_t n = std::strlen(token);
      if (text.compare(i, n, token) == 0) {
        out += '"';
        out += token;
        out += '"';
        i += n - 1;
        replaced = true;
        break;
      }
    }
    if (!replaced) out.push_back(c);
  }
  return out;
}

// Nesting beyond this is refused before parsing: the parser itself copes, but copying or
// printing a value recurses once per level, and a file of a few MB of '[' overflows the stack.
// COCO and label files nest 4 or 5 levels deep.
constexpr int kMaxNesting = 256;

void check_nesting(const std::string& text, const std::string& path) {
  int depth = 0;
  size_t line = 1;
  bool in_string = false;
  for (size_t i = 0; i < text.size(); ++i) {
    const char c = text[i];
    if (c == '\n') ++line;
    if (in_string) {
      if (c == '\\') {
        ++i;
      } else if (c == '"') {
        in_string = false;
      }
    } else if (c == '"') {
      in_string = true;
    } else if (c == '[' || c == '{') {
      if (++depth > kMaxNesting) {
        throw Error(path, "malformed JSON: nested deeper than " + std::to_string(kMaxNesting) +
                              " levels at line " + std::to_string(line));
      }
    } else if (c == ']' || c == '}') {
      --depth;
    }
  }
}

std::string errno_text() { return std::strerror(errno); }

}  // namespace

nlohmann::json read_json_file(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw Error(path, "cannot open: " + errno_text());
  std::stringstream buffer;
  buffer << in.rdbuf();
  if (in.bad()) throw Error(path, "read failed: " + errno_text());
  const std::string text = buffer.str();
  check_nesting(text, path);
  try {
    return nlohmann::json::parse(quote_non_finite_tokens(text));
  } catch (const nlohmann::json::exception& e) {
    // e.what() is "[json.exception.parse_error.101] parse error at line 3, column 5: ...", or
    // "[json.exception.out_of_range.406] number overflow parsing '1e400'" for a number beyond
    // double's range.
    std::string what = e.what();
    const size_t bracket = what.find("] ");
    if (bracket != std::string::npos) what = what.substr(bracket + 2);
    throw Error(path, "malformed JSON: " + what);
  }
}

double json_number(const nlohmann::json& value, const std::string& what) {
  if (value.is_number()) {
    const double v = value.get<double>();
    if (std::isnan(v)) throw Error("", what + " is NaN");
    if (!std::isfinite(v)) throw Error("", what + " is infinite");
    return v;
  }
  if (value.is_null()) throw Error("", what + " is missing (null)");
  if (value.is_string()) {
    const std::string s = value.get<std::string>();
    if (s == "NaN") throw Error("", what + " is NaN");
    if (s == "Infinity" || s == "-Infinity") throw Error("", what + " is infinite");
  }
  throw Error("", what + " is not a number (found " + std::string(value.type_name()) + ")");
}

int64_t json_integer(const nlohmann::json& value, const std::string& what) {
  if (value.is_number_integer()) return value.get<int64_t>();
  const double v = json_number(value, what);
  if (v != std::floor(v) || std::fabs(v) > 9.0e15) {
    throw Error("", what + " is not an integer (found " + value.dump() + ")");
  }
  return static_cast<int64_t>(v);
}

void write_file_atomic(const std::string& path, const std::string& bytes) {
  const fs::path target(path);
  std::error_code ec;
  if (target.has_parent_path()) {
    fs::create_directories(target.parent_path(), ec);
    if (ec)
      throw Error(path,
                  "cannot create folder " + target.parent_path().string() + ": " + ec.message());
  }
  const std::string tmp = path + ".tmp." + std::to_string(::getpid());
  {
    std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
    if (!out) throw Error(path, "cannot write " + tmp + ": " + errno_text());
    out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
    out.flush();
    if (!out) {
      const std::string reason = errno_text();
      std::remove(tmp.c_str());
      throw Error(path, "write failed: " + reason);
    }
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    const std::string reason = errno_text();
    std::remove(tmp.c_str());
    throw Error(path, "cannot rename " + tmp + " into place: " + reason);
  }
}

void write_json_atomic(const std::string& path, const nlohmann::json& value, int indent) {
  std::string text = value.dump(indent);
  text.push_back('\n');
  write_file_atomic(path, text);
}

void write_image_atomic(const std::string& path, const cv::Mat& image) {
  const std::string ext = fs::path(path).extension().string();
  if (ext.empty()) throw Error(path, "image path has no extension (expected .png)");
  std::vector<uchar> encoded;
  bool ok = false;
  try {
    ok = cv::imencode(ext, image, encoded);
  } catch (const cv::Exception& e) {
    throw Error(path, std::string("cannot encode image: ") + e.what());
  }
  if (!ok) throw Error(path, "cannot encode image as " + ext);
  write_file_atomic(path, std::string(encoded.begin(), encoded.end()));
}

cv::Mat read_image(const std::string& path) {
  std::error_code ec;
  if (!fs::is_regular_file(path, ec)) throw Error(path, "image file not found");
  cv::Mat image = cv::imread(path, cv::IMREAD_UNCHANGED);
  if (image.empty()) throw Error(path, "cannot decode image");
  return image;
}

std::string join_path(const std::string& root, const std::string& path) {
  if (root.empty() || fs::path(path).is_absolute()) return path;
  return (fs::path(root) / path).string();
}

std::string parent_folder(const std::string& path) { return fs::path(path).parent_path().string(); }

}  // namespace data
}  // namespace jfd3
